# The held-out split of `data` (the clips `data.val_fraction` holds out of the training data): the
# evaluation set of data=physical_ai_av runs (eval_data/physical_ai_av.yaml picks it), and what every
# held-out report scored before eval_data=synthetic.
source: held_out
