# The tiny stand-in: Alpamayo's architecture at ~1.05M parameters, for tests and the embedded default.
# 64x64 frames, patch 8, merge 4 -> 4 image tokens per frame; 3 text layers with one DeepStack tap.
# the frozen parts' dtype for a run (float32 | bfloat16); trained parts keep fp32 master weights
dtype: float32
model_type: alpamayo_r1
vlm:
  text:
    vocab_size: 668  # 256 text + 384 <i*> + 28 specials
    hidden_size: 64
    intermediate_size: 192
    # 3, not 2: with 2 only the last layer's cached frame KV can go stale under streaming, and the
    # third layer lifted held-out greedy CoC accuracy 0.58 -> 0.62 at the same sft wall time
    # (stage 1 without the future-path tokens pays for it)
    num_hidden_layers: 3
    num_attention_heads: 4
    num_key_value_heads: 2
    # head_dim bounds how sharply a query can single out one of the keys (q/k are RMS-normed, so
    # logits stay below ~sqrt(head_dim)); at 16 the CoC positions could not pick a light or a brake
    # lamp out of 256 image tokens (merge 2). Qwen3-VL uses 128.
    head_dim: 32
    rms_norm_eps: 1.0e-6
    rope_theta: 10000.0
    mrope_section: [6, 5, 5]  # Qwen3-VL's [24, 20, 20] scaled to head_dim 32
    max_position_embeddings: 4096
  vision:
    depth: 2
    hidden_size: 32
    intermediate_size: 64
    num_heads: 2
    patch_size: 8
    temporal_patch_size: 2
    # 4x4 patches (32x32 px) per image token: 64 image tokens for 4 cameras x 4 frames instead of
    # 256 at merge 2. With 256 the decoder did not learn to pick the few tokens holding a light or a
    # brake lamp (the CoC ignored which window's frames it read); fewer, wider tokens give it fewer
    # keys to choose among, and the merger still sees every patch. It also shortens the sequence
    # (~335 tokens instead of ~527), so training steps are cheaper.
    spatial_merge_size: 4
    out_hidden_size: 64
    num_position_embeddings: 64
    deepstack_visual_indexes: [0]
  # the tiny word tokenizer puts Qwen's specials first (flashdrive_train.model.tokens.QWEN_SPECIALS)
  image_token_id: 5
  video_token_id: 6
  vision_start_token_id: 3
  vision_end_token_id: 4
expert:
  hidden_size: 64
  intermediate_size: 128
  num_attention_heads: 4
  head_dim: 32  # the VLM's: the expert reads its cache
action_in_proj:
  hidden_size: 64
  num_enc_layers: 2
  num_fourier_feats: 8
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
  base_vocab_size: 256
  num_future_bins: 128
  num_history_bins: 256
  traj_vocab_size: 384
  im_start_token_id: 1
  im_end_token_id: 2
image:
  min_pixels: 4096
  max_pixels: 4096
window:
  num_frames: 4
  num_history_steps: 16
  num_future_steps: 64
  image_height: 64
  image_width: 64
