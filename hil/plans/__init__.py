"""What a test plan may use: the plan API (`from hil import ...`), the pilot, the measures,
the pytest plugin and the paper table. May import bench and every room below it."""
