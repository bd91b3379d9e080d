"""Reports drawn from the results tables: the paper's figures, learning curves, rliable statistics and their figures, the Markdown tables."""
