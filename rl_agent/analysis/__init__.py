"""Analysis: reports from run directories and bags, experiment grids."""
