# A fixed evaluation set for every held-out report (sft, streaming_ft, drafter, eval, closed_loop,
# velocity): clips of the same synthetic world as `data` (data.world), from their own seed range, so
# no job trains on them. Refused when [seed, seed + num_clips) overlaps the training clips'
# [data.seed, data.seed + data.num_clips). Prepared once per setting, like data (a folder keyed by
# the settings under prepared_root), and reused by every later job. Any other fixed set:
# eval_data.seed=… eval_data.num_clips=…
source: synthetic
seed: 1000000  # clip i is generated from seed + i, as in data
# 48: on the default stand-in the streaming gap's per-clip paired s.d. is 0.11 m (31 clips, 10 windows
# each; scripts/staleness.py), ~0.17 m at streaming_ft's 4 summary windows per clip, so 0.1 m is ~4
# standard errors; the fine-tune's gain varies more (s.d. ~0.5 m: 0.1 m is ~1.4 s.e.; name more clips
# with eval_data.num_clips=200 for that). More clips lengthen every first run's reports on 2 cores.
num_clips: 48
world: ${data.world}  # the training world, whatever data.world.* overrides say
prepared_dir: null
prepared_root: ${data.prepared_root}
part_size: ${data.part_size}
prepare_workers: ${data.prepare_workers}
strict: ${data.strict}
