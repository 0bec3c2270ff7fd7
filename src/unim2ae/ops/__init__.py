"""Ops: each a short pure-torch reference plus a fast path with the same signature (voxelize, scatter,
ragged window attention, deformable attention, Chamfer, sine positional embeddings)."""
