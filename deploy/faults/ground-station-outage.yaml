# ground-station-outage: the database and the aggregator cannot be reached for 60 s (their link to
# the router is cut at the TCP proxy). UAVs keep flying with their last model, outboxes keep what
# they could not deliver, and federated rounds resume when the link is back.
name: ground-station-outage
description: database and aggregator unreachable for 60 s
faults:
  - kind: partition
    label: "ground station (db + aggregator) unreachable"
    start_s: 10
    duration_s: 60
