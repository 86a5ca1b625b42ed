# prepare: clips from data=<source> -> a Hugging Face dataset at data.prepared_dir, one row per clip,
# frames at the model's resolution stored once per clip.
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
  - _self_

job: prepare
