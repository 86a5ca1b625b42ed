# A fixed evaluation set for every held-out report (sft, streaming_ft, drafter, eval, closed_loop,
# velocity): clips of the same synthetic world as `data` (data.world), from their own seed range, so
# no job trains on them. Refused when [seed, seed + num_clips) overlaps the training clips'
# [data.seed, data.seed + data.num_clips). Prepared once per setting, like data (a folder keyed by
# the settings under prepared_root), and reused by every later job. Any other fixed set:
# eval_data.seed=… eval_data.num_clips=…
source: synthetic
seed: 1000000  # clip i is generated from seed + i, as in data
num_clips: 128
world: ${data.world}  # the training world, whatever data.world.* overrides say
prepared_dir: null
prepared_root: ${data.prepared_root}
part_size: ${data.part_size}
prepare_workers: ${data.prepare_workers}
strict: ${data.strict}
