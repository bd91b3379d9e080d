"""What a grid is: its cells, its file's fields, the checks against the registries, the model-selection space and the pre-registered variant rules."""
