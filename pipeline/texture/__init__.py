"""UV atlas and texture baking of the decimated mesh (field colour or frames)."""
