# packet-loss: real packet loss at the IP level: the UAV processes run inside a network namespace
# whose veth drops 30% of the packets both ways (iptables' statistic match) for 60 s. TCP turns the
# loss into delay and retransmits. Needs root and iptables; elsewhere the fault is skipped, saying so.
name: packet-loss
description: 30% IP packet loss on the UAV processes' link for 60 s (netns + iptables)
faults:
  - kind: loss
    label: "UAV processes: 30% packet loss (netns + iptables)"
    start_s: 10
    duration_s: 60
    targets: ["uav *"]
    loss: 0.3
