"""Physics validation: the grid policy flown as quadrotors in a rigid-body simulator (issue 21).

``seam.Simulator`` is the one interface the validator talks to (reset a layout, set debris, command
waypoints, advance, read poses, render); ``mujoco_sim.MujocoSim`` is its MuJoCo backend. The pure
numpy cores are ``control`` (reference trajectories, the cascaded position / attitude controller,
the mixer) and ``disturbance`` (Dryden-style gusts, GPS error, rotor drag); ``quadrotor`` holds the
platform's cited parameters and writes the MJCF model; ``validate`` couples the grid world, the
policy and a simulator; ``report`` writes the results; ``cli`` is ``dreus validate physics``.
"""
