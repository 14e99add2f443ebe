"""Thin rclpy glue: one module per node; message <-> array conversion lives in ``convert.py``."""
