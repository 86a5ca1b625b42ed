# What data=physical_ai_av runs score: the held-out split of their own clips. Jobs select
# `eval_data: ${data}` (the option named like the data group's), so each data source names its
# evaluation set here; eval_data=held_out or eval_data=synthetic on the command line pick one directly.
defaults:
  - held_out
  - _self_
