# No logger: metrics still go to the progress bar and the job's result JSON.
{}
