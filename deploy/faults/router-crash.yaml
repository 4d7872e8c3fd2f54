# router-crash: the Zenoh router is SIGKILLed; the launcher restarts it on the same port and every
# client reconnects by itself.
name: router-crash
description: the router SIGKILLed and restarted
faults:
  - kind: router_restart
    label: "router SIGKILLed"
    start_s: 15
