# uav-attrition: 20% of the UAV processes (at least one) are SIGKILLed; the launcher restarts them
# and their UAVs rejoin (hovering meanwhile).
name: uav-attrition
description: 20% of the UAV processes SIGKILLed
faults:
  - kind: kill
    label: "20% of UAV processes SIGKILLed"
    start_s: 15
    targets: ["uav *"]
    share: 0.2
