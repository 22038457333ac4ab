"""What describes a module and its links: the definitions every package of the stack shares.

Faces and sizes (`faces`), the camera and tag calibration (`calibration`), every wire constant
(`enums`), the phase protocol (`phases`), link signing (`signing`) and which link addresses
need it (`bindings`), the one per-datagram MAVLink parser (`datagram`), the Zenoh session
helper (`zenoh_session`) and the camera / latch sensor seams (`sensors`). `onboard`, `gcs` and
`sitl_mock` import these; this sub-package imports nothing of theirs (only `planner`, pymavlink
and the standard library; zenoh only in `zenoh_session`), so the flight code runs with no
simulator installed.
"""
