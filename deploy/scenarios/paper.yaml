# paper: the paper's experiments (150 UAVs; also run with uavs=50 and uavs=100), 1000 episodes.
# The paper leaves the grid open; 128x128 ground cells of 10 m (1.28 km a side), 10 levels.
size_x: 128
size_y: 128
size_z: 10
uavs: 150
survivors: 500
debris: 100
max_steps: 300
buildings: 300
building_max_side: 4
summary_cells: 8
reward_window: 5
reacquaintance_steps: 50
