# collapsed: everything at once, as after a collapse of infrastructure: lossy radio, a ground
# station outage, a router crash and UAV attrition.
name: collapsed
description: lossy radio, ground station outage, router crash and UAV attrition together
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
  - kind: partition
    label: "ground station (db + aggregator) unreachable"
    start_s: 20
    duration_s: 60
  - kind: router_restart
    label: "router SIGKILLed"
    start_s: 40
  - kind: kill
    label: "20% of UAV processes SIGKILLed"
    start_s: 50
    targets: ["uav *"]
    share: 0.2
