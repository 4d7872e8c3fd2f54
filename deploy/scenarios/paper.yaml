# paper: the paper's experiments (150 UAVs; also run with uavs=50 and uavs=100), 1000 episodes.
# The paper leaves the grid open; 128x128 ground cells of 10 m (1.28 km a side), 10 levels of 10 m.
# Physical units: a step is 2 s, so a UAV flies 5 m/s (a survey pace for small multirotors), a
# survivor walks 1.0-1.4 m/s (0.2-0.3 cells a step), an episode is 10 minutes of flight.
# Coverage is the paper's: a ground cell is visited when a UAV is over it; the camera (footprint
# widening with altitude) is for detecting survivors and assessing damage only.
size_x: 128
size_y: 128
size_z: 10
uavs: 150
survivors: 500
max_steps: 300
coverage_rule: visited
buildings: 300
building_max_side: 4
tall_share: 0.3
debris: 1500
debris_speed_mps: 0.5
summary_cells: 8
reward_window: 5
reacquaintance_s: 100.0
# The camera: a person is recognised within 1 cell of the point below from altitude 5 up (3x3 cells,
# 30 m square), with a chance that falls with distance, 0.95 exp(-0.3 (d - 1)): 0.3 at 50 m, 0.09 at 90 m.
footprint_slope: 0.2
detect_decay: 0.3
