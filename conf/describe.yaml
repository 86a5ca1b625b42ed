# describe: build a model preset (on the meta device: shapes only, no memory) and print its
# module tree with parameter counts per component.
defaults:
  - paths: default
  - hydra: default
  - model: tiny
  - _self_

job: describe
# "meta" builds shapes only, so the real 10B presets describe in a second on a laptop.
device: meta
