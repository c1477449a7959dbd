"""Network layer: wire format and authentication, UDP transport, clock offset, per-peer delay buffers.

    wire       Codec (encode_* / decode -> (msg, reason)), ReplayGuard, message types, Reason
    auth       Hmac, TAG_LEN, load_key, require_key_for
    transport  UdpEndpoint (non-blocking send / drain)
    clock      ClockSync (NTP-style, minimum RTT)
    peers      PeerInbox (ring by sender tick, read through delay.sample_delayed)
    delay      sample_delayed (shared with the simulator)

Everything except ``transport`` is pure logic; see each module's docstring.
"""
