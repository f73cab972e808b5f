"""quadmanip_bringup: Scenarios, the quadmanip command, ROS-graph and in-process runners, recorder, reports and replay."""
