# wide-camera: the `paper` preset as it was before 2026-12-17, for comparison. Every ground cell in
# a camera footprint counts as covered (7x7 cells a step at altitude 9), which makes a 50-UAV swarm
# cover 99.8 % of the grid in 300 steps: every experiment on it saturates.
size_x: 128
size_y: 128
size_z: 10
uavs: 150
survivors: 500
debris: 100
debris_speed_mps: 2.5
max_steps: 300
buildings: 300
building_max_side: 4
summary_cells: 8
reward_window: 5
reacquaintance_s: 100.0
coverage_rule: seen
