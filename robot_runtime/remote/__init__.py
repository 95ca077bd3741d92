"""The remote brain over zenoh: the body node next to the robot, its watchdog and event log."""
