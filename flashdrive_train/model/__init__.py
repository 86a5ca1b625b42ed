"""The Alpamayo-layout VLA, written once for training and inference."""
