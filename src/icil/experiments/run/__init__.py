"""Running a grid: the resumable runner and its worker processes, the sweep's files and state, the suites as a cell sees them, model selection and the calibrations."""
