# prepare: clips from data=<source> -> a Hugging Face dataset, one row per clip, frames at the model's
# resolution stored once per clip, in the folder every job with the same data and model settings
# reads (conf/data/*.yaml: prepared_dir / prepared_root). Pass the job's model= to prepare for it.
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - data: synthetic
  - eval_data: ${data}  # the clips held-out reports score (conf/eval_data/): synthetic, or held_out for data=physical_ai_av
  - logger: none  # logger=csv|wandb records the config, the report's figures, tables and PNGs
  - _self_

job: prepare
