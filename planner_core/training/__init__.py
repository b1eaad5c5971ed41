"""Training: samples rendered from procedural scenes and their cache, the draw weights of the
mix, batches, losses, the training loop, checkpoints (safetensors and their JSON sidecars) and
the open-loop evaluation on held-out samples."""
