"""Paper B error budget: dual-side coordinate chain, sensitivities, Monte Carlo, allocation. No ROS."""
