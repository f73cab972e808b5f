"""quadmanip_control: DOb inner loops, attitude loop, allocation, task-space impedance law and reference trajectories (cores) with their nodes."""
