"""Launching and running the node graph in one process (rclpy): the launcher and ``run``."""
