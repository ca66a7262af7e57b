"""The link stage: the client side of the AR.Drone 2 protocol. `core.LinkCore`
is the logic (no sockets, no clock; both runtimes drive it), `io.LinkIO` the
real sockets around it, `video.H264Decoder` the H.264 decoder, and
`inspect` the `dronehold inspect` tool for captures."""
