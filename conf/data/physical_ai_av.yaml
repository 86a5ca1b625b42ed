# A local copy of NVIDIA's PhysicalAI-AV dataset, read through the physical-ai-av devkit (offline).
# data.root: the folder the dataset's own download leaves (files at their repository paths), or a
# Hugging Face cache (a hub dir or the datasets--nvidia--PhysicalAI-Autonomous-Vehicles folder).
source: physical_ai_av
root: ???
clip_ids: null  # a list of clip UUIDs; null = every valid clip in clip_index.parquet
max_clips: null
# navigation per window (Alpamayo 1.5's route text): a .json list of NVIDIA's navigation annotations
# (clip_id, t0_relative, nav_text: alpamayo-recipes data/pai_nav.py) or a .csv / .parquet with those
# columns (or t0_us for the time); each instruction goes to the clip's nearest pose. null: none
nav_table: null
# Prepared once per distinct setting, shared by `prepare` and every job: null = the folder
# <prepared_root>/<source>-<fingerprint of every setting that shapes the data> (source settings, clip
# ids, cameras, image size, window shape). A folder set here must be new, empty or prepared for the
# same settings; prepare refuses any other and deletes nothing it did not write.
prepared_dir: null
prepared_root: ${paths.cache_dir}/prepared
part_size: 16
prepare_workers: 2  # processes that load and encode clips
strict: false
# training jobs
batch_size: 8
num_workers: 2
val_fraction: 0.05
per_clip_cap: 150
record_samples: null  # a folder: each rank appends the (clip, start, L) it trains on to rank<r>.jsonl
