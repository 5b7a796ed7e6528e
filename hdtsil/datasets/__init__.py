"""Datasets: the trajectory buffer out to LeRobot and LeRobot datasets back in."""
