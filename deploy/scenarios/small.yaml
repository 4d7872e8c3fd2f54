# small: demos and CI training. A 24x24 ground, 6 levels.
size_x: 24
size_y: 24
size_z: 6
uavs: 10
survivors: 50
debris: 10
max_steps: 100
buildings: 20
building_max_side: 2
summary_cells: 4
reward_window: 5
reacquaintance_s: 60.0    # 30 steps of 2 s
# Kept on DREUS's first coverage rule (the camera footprint counts as covered) until the shipped
# small checkpoint is retrained under the paper's rule; debris drifts 2.5 m/s (one cube every other step).
coverage_rule: seen
debris_speed_mps: 2.5
