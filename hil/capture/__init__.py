"""Where demonstrations come from: the simulated training environment and ROS bag writing."""
