"""Datasets: the LeRobot format (v3.0 writer, v3.0 and v2.1 reader) and Meta-World recording."""
