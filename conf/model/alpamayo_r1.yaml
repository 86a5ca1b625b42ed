# Alpamayo-R1-10B shapes (Qwen3-VL-8B backbone + 2.3B expert), as its released config.json gives them.
# Usable with random weights for latency work, or with load_vla(<checkpoint dir>).
# the frozen parts' dtype for a run (float32 | bfloat16); trained parts keep fp32 master weights
dtype: float32
model_type: alpamayo_r1
vlm:
  text:
    vocab_size: 155697
    hidden_size: 4096
    intermediate_size: 12288
    num_hidden_layers: 36
    num_attention_heads: 32
    num_key_value_heads: 8
    head_dim: 128
    rms_norm_eps: 1.0e-6
    rope_theta: 5000000.0
    mrope_section: [24, 20, 20]
    max_position_embeddings: 262144
  vision:
    depth: 27
    hidden_size: 1152
    intermediate_size: 4304
    num_heads: 16
    patch_size: 16
    temporal_patch_size: 2
    spatial_merge_size: 2
    out_hidden_size: 4096
    num_position_embeddings: 2304
    deepstack_visual_indexes: [8, 16, 24]
  image_token_id: 151655
  video_token_id: 151656
  vision_start_token_id: 151652
  vision_end_token_id: 151653
expert:
  hidden_size: 2048
  intermediate_size: 8256
  num_attention_heads: 16
  head_dim: 128
  dtype: bfloat16  # the release's expert_cfg.dtype: keep_same_dtype rounds the action head's buffers to it
action_in_proj:
  hidden_size: 512
  num_enc_layers: 2
  num_fourier_feats: 20
  max_freq: 100.0
action_space:
  n_waypoints: 64
  dt: 0.1
diffusion:
  num_inference_steps: 10
tokens:
  base_vocab_size: 151669
  num_future_bins: 3000
  num_history_bins: 1000
  traj_vocab_size: 4000
  im_start_token_id: 151644
  im_end_token_id: 151645
image:
  min_pixels: 163840
  max_pixels: 196608
window:
  num_frames: 4
  num_history_steps: 16
  num_future_steps: 64
  image_height: 1080
  image_width: 1920
