"""Offline work on recordings and scenarios, without ROS: replay, analysis, studies, paper A's reading."""
