# small: demos and CI training. A 24x24 ground, 6 levels.
size_x: 24
size_y: 24
size_z: 6
uavs: 10
survivors: 50
debris: 30    # 1 % of the air, as on the paper preset
max_steps: 100
buildings: 20
building_max_side: 2
summary_cells: 4
reward_window: 5
reacquaintance_s: 60.0    # 30 steps of 2 s
# The paper preset's rules at a small size: cells visited (not merely seen) are covered, the camera
# (footprint slope 0.2, detection decay 0.3) only detects, 30 % of the towers reach the top level,
# debris drifts 0.5 m/s; 2 s steps (UAVs 5 m/s).
coverage_rule: visited
footprint_slope: 0.2
detect_decay: 0.3
tall_share: 0.3
debris_speed_mps: 0.5
