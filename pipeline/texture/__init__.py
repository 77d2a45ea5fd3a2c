"""UV atlas and texture baking of the decimated mesh (field colour or frames), and the
surface that neither the frames' texture nor the silhouettes pin (support)."""
