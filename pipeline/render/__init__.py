"""Rerendering meshes into cameras and image error metrics (shared by evaluation stages)."""
