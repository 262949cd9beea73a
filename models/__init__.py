"""The Camera Ray Token network: encoders, ray DiT, pose and render heads, losses and checkpoints."""
