# tiny: unit tests. A 12x12 ground, 4 levels (UAVs fly at 1..3).
size_x: 12
size_y: 12
size_z: 4
uavs: 3
survivors: 10
debris: 2
max_steps: 40
buildings: 6
building_max_side: 2
summary_cells: 3
reward_window: 3
reacquaintance_s: 20.0    # 10 steps of 2 s
# Kept on DREUS's first coverage rule (the camera footprint counts as covered) until the shipped
# small checkpoint is retrained under the paper's rule; debris drifts 2.5 m/s (one cube every other step).
coverage_rule: seen
debris_speed_mps: 2.5
