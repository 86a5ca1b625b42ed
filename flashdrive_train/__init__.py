"""flashdrive_train: training recipes that make reasoning driving VLAs fast enough for real-time control."""

__version__ = "0.1.0"
