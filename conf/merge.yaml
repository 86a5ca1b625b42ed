# merge: the checkpoints people serve. streaming_ft=<export>: base + that overlay as one full checkpoint
# in the base's layout (a release's bf16 shards + index and config.json), read by load_vla and by
# Alpamayo's from_pretrained; hf_vlm=true: the base's VLM as a transformers Qwen3-VL folder
# (<export>/hf_vlm), what vLLM / SGLang serve.
defaults:
  - paths: default
  - hydra: default
  - logger: none  # logger=csv|wandb records the config
  - _self_

job: merge
base: null  # required: the checkpoint dir (a release folder or a run's export/)
backbone: null  # a release base's backbone folder; null = its vlm_name_or_path as a folder or in the HF cache
streaming_ft: null  # a streaming_ft export of this base, overlaid on it; null = no merged checkpoint
hf_vlm: false  # also write <export>/hf_vlm
dtype: bfloat16  # every floating tensor's dtype (the release's); float32 keeps the overlay's fp32 masters
