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
# The paper's coverage rule (a cell is covered when a UAV is over it); the camera keeps the default
# field of view (slope 1/3) and debris drifts 2.5 m/s (one cube every other 2 s step), so that unit
# tests see cameras and debris at work on a small grid.
coverage_rule: visited
debris_speed_mps: 2.5
