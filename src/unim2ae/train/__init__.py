"""Pre-training: loop, optimiser and schedule, checkpoints, distributed (torchrun), logging, export."""
