# Survivor mobility per disaster type: the shipped DEFAULTS (see provenance). Read by
# services.env.mobility.load_mobility_params; a scenario picks another file with `mobility_params: FILE`.
#
# Flight (displacement) law, metres: P(dr) ~ (dr + dr0_m)^-beta * exp(-dr / kappa_m) on [dr_min_m, dr_max_m]
# Pause law, seconds:                P(t)  ~ (t + pause_t0_s)^-pause_alpha * exp(-t / pause_tau_s)
#                                    on [pause_min_s, pause_max_s]
# trapped_share: share of survivors that never move; speed_mps: walking speed during a flight.
#
# Common choices (all types):
# - beta 1.75 is Gonzalez et al.'s exponent; dr0 (1.5 km there) and the cutoff (tens to hundreds of km
#   there, measured over a country) are scaled down ten-fold or more to a disaster area of roughly
#   0.25-1.3 km across (24x24 to 128x128 cells of 10 m): dr0 150 m, kappa 2 km.
# - dr_min_m 10 m: one cell, and about the accuracy of a phone's position fix; dr_max_m 5 km: longer
#   flights are rare under the cutoff. A flight longer than the grid is not lost: the walker bounces
#   off the border (and off buildings) and walks on for the flight's time.
# - pause exponent 1.8 = 1 + 0.8 after Song et al. (Nature Physics 2010, P(t) ~ t^(-1-0.8) with a cutoff
#   of ~17 h), with the cutoff scaled to an episode of tens of minutes (30 min) and t0 of one minute;
#   pauses from 10 s (one world step) to 2 h.
# - speed 1.2 m/s: ordinary walking pace. Speed cannot be measured from sparse geotags, so even a fitted
#   file keeps these values.
# The differences between types below are modelling ASSUMPTIONS (stated next to each), not measurements.

provenance: >
  Shipped defaults, NOT fitted on data. These are generic human-mobility values (Gonzalez, Hidalgo and
  Barabasi, Nature 453, 779 (2008): displacement exponent beta ~1.75, offset dr0 ~1.5 km, with an
  exponential cutoff kappa; pause exponent after Song et al., Nature Physics 6, 818 (2010)) scaled down
  to a disaster area a few hundred metres to about a kilometre across, with per-type adjustments that
  are assumptions stated in the comments of this file. They are not fitted on the Wang & Taylor (2016)
  disaster data (Dryad doi 10.5061/dryad.88354), which cannot be downloaded on these machines. To use
  fitted values: download that CSV elsewhere, run `dreus mobility fit CSV --out FILE`, and set
  `mobility_params: FILE` in the scenario.

typhoon:
  # Flooding cuts people off and many shelter in place: more trapped (15 %) and longer pauses
  # (cutoff 1 h) than the generic values; wading and wind slow walking (1.1 m/s).
  beta: 1.75
  dr0_m: 150.0
  kappa_m: 2000.0
  dr_min_m: 10.0
  dr_max_m: 5000.0
  pause_alpha: 1.8
  pause_t0_s: 60.0
  pause_tau_s: 3600.0
  pause_min_s: 10.0
  pause_max_s: 7200.0
  trapped_share: 0.15
  speed_mps: 1.1

earthquake:
  # Collapsed buildings trap their occupants: the largest trapped share of the five (30 %). Debris in
  # the streets shortens trips: cutoff 1 km instead of 2 km.
  beta: 1.75
  dr0_m: 150.0
  kappa_m: 1000.0
  dr_min_m: 10.0
  dr_max_m: 5000.0
  pause_alpha: 1.8
  pause_t0_s: 60.0
  pause_tau_s: 1800.0
  pause_min_s: 10.0
  pause_max_s: 7200.0
  trapped_share: 0.3
  speed_mps: 1.2

winter_storm:
  # Snow and ice slow walking (1.0 m/s, the low end of walking speeds) and shorten trips (cutoff 1 km);
  # people stay indoors longer (pause cutoff 1 h); some are snowed in (10 % trapped).
  beta: 1.75
  dr0_m: 150.0
  kappa_m: 1000.0
  dr_min_m: 10.0
  dr_max_m: 5000.0
  pause_alpha: 1.8
  pause_t0_s: 60.0
  pause_tau_s: 3600.0
  pause_min_s: 10.0
  pause_max_s: 7200.0
  trapped_share: 0.1
  speed_mps: 1.0

thunderstorm:
  # A short, local event with little structural damage: the generic values and few trapped (5 %).
  beta: 1.75
  dr0_m: 150.0
  kappa_m: 2000.0
  dr_min_m: 10.0
  dr_max_m: 5000.0
  pause_alpha: 1.8
  pause_t0_s: 60.0
  pause_tau_s: 1800.0
  pause_min_s: 10.0
  pause_max_s: 7200.0
  trapped_share: 0.05
  speed_mps: 1.2

wildfire:
  # People evacuate rather than shelter: a heavier flight tail (beta 1.5) and a longer cutoff (4 km),
  # shorter pauses (cutoff 15 min), a brisk pace (1.4 m/s, the high end of walking speeds), and few
  # trapped (5 %, those cut off by the fire).
  beta: 1.5
  dr0_m: 150.0
  kappa_m: 4000.0
  dr_min_m: 10.0
  dr_max_m: 5000.0
  pause_alpha: 1.8
  pause_t0_s: 60.0
  pause_tau_s: 900.0
  pause_min_s: 10.0
  pause_max_s: 7200.0
  trapped_share: 0.05
  speed_mps: 1.4
