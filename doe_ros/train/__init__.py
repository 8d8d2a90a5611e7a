"""Training loops for the image tokenizer and the world model (torchrun/DDP)."""
