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
reacquaintance_steps: 30
