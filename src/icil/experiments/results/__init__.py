"""The results tables: their columns, their schema version and the one-off migration of older folders."""
