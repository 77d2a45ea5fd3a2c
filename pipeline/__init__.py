"""NeuralMeshing: complete, metric, textured object meshes from casual videos."""

__version__ = "0.1.0"
