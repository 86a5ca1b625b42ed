# CPU benchmark size: large enough that per-stage time ratios mean something (~25M parameters),
# small enough to run a clip on 2 cores. 128x128 frames -> 64 image tokens per frame.
# the frozen parts' dtype for a run (float32 | bfloat16); trained parts keep fp32 master weights
dtype: float32
model_type: alpamayo_r1
vlm:
  text:
    vocab_size: 1052  # 640 text + 384 <i*> + 28 specials
    hidden_size: 512
    intermediate_size: 1536
    num_hidden_layers: 6
    num_attention_heads: 8
    num_key_value_heads: 2
    head_dim: 64
    rms_norm_eps: 1.0e-6
    rope_theta: 1000000.0
    mrope_section: [12, 10, 10]
    max_position_embeddings: 16384
  vision:
    depth: 4
    hidden_size: 192
    intermediate_size: 768
    num_heads: 4
    patch_size: 8
    temporal_patch_size: 2
    spatial_merge_size: 2
    out_hidden_size: 512
    num_position_embeddings: 256
    deepstack_visual_indexes: [1, 2]
  image_token_id: 5
  video_token_id: 6
  vision_start_token_id: 3
  vision_end_token_id: 4
expert:
  hidden_size: 256
  intermediate_size: 768
  num_attention_heads: 4
  head_dim: 64
action_in_proj:
  hidden_size: 128
  num_enc_layers: 2
  num_fourier_feats: 20
  max_freq: 100.0
action_space:
  n_waypoints: 64
  dt: 0.1
  # z-scoring statistics of the synthetic world (scripts/action_stats.py --clips 64);
  # Alpamayo's real-data values (alpamayo_r1.yaml) leave its curvature at a third of unit scale
  accel_mean: -0.2806
  accel_std: 1.1636
  curvature_mean: -0.000185
  curvature_std: 0.007895
diffusion:
  num_inference_steps: 10
tokens:
  base_vocab_size: 640
  num_future_bins: 128
  num_history_bins: 256
  traj_vocab_size: 384
  im_start_token_id: 1
  im_end_token_id: 2
image:
  min_pixels: 16384
  max_pixels: 16384
window:
  num_frames: 4
  num_history_steps: 16
  num_future_steps: 64
  image_height: 128
  image_width: 128
