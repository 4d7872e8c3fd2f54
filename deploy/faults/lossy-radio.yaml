# lossy-radio: the swarm's radio links lose 30% of their messages and lag 200 +- 100 ms, for a minute.
# Shaped: what the env sends the UAVs (observations, states), the cells, damage and sightings it
# reports for them, and everything the UAV processes send (actions, local models).
name: lossy-radio
description: UAV radio links at 30% loss and 200 +- 100 ms for 60 s
faults:
  - kind: link
    label: "UAV links: 30% loss, 200 +- 100 ms"
    start_s: 10
    duration_s: 60
    roles: [env]
    pattern: "dreus/*/uav/**"
    drop: 0.3
    delay_ms: 200
    jitter_ms: 100
  - kind: link
    label: "UAV reports: 30% loss, 200 +- 100 ms"
    start_s: 10
    duration_s: 60
    roles: [env]
    pattern: "dreus/*/$*/env/**"
    drop: 0.3
    delay_ms: 200
    jitter_ms: 100
  - kind: link
    label: "UAV processes: 30% loss, 200 +- 100 ms"
    start_s: 10
    duration_s: 60
    roles: [uavproc]
    pattern: "dreus/**"
    drop: 0.3
    delay_ms: 200
    jitter_ms: 100
