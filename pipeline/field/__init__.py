"""Neural SDF field (NeuS2-style) in pure PyTorch.

- ``encoding``: multiresolution hash grid with a hand-derived spatial gradient.
- ``model``: ``NeuSField`` (SDF MLP with geometric init + colour MLP).
- ``render``: rays, occupancy grid, fixed-size sample buckets, NeuS volume rendering.
- ``train``: ``train_field`` (resumable, deterministic on CPU).
- ``config``: ``FieldConfig`` presets (quick / default / gpu) and ``resolve_preset``.

Submodules import torch; this package file does not, so ``pipeline.params`` stays light.
"""
