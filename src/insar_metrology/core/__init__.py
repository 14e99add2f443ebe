"""
ROS-free core: frames, paper A geometry, mast dynamics, sensors, measurement model, filter.

Nothing in this package imports rclpy or any ROS message package; ``tests/core/test_layering.py``
enforces it.
"""
