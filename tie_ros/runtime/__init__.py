"""runtime: the live twin (rclpy-free) and its preview worker process."""
