"""MAVLink on the wire, pure (no sockets, no files, no clocks): one home for what the emulator
(``sitl/``), the ground station's links (``cduuf_mav/vehicle_link/``, its keep-alive), the
``.tlog`` reader and writer, the recording hook and replay need to know about MAVLink bytes.

- :mod:`.frame`: framing (where a frame starts and ends in a datagram), header fields;
- :mod:`.crc`: the checksum (CRC-16/MCRF4XX with CRC_EXTRA, in C) and the dialect's CRC_EXTRA;
- :mod:`.signature`: the MAVLink 2 signature's byte layout (keys and rules: ``cduuf_mav.signing``);
- :mod:`.setpoint`: the ground station's acceleration setpoint encoder, unsigned and signed;
- :mod:`.telemetry`: fast decoders of the telemetry the links read at rate (``FAST_DECODERS``);
- :mod:`.px4_modes`: PX4's ``custom_mode`` values and the emulator's flight modes;
- :mod:`.units`: field encodings shared by the encoders (cm/s int16).

pymavlink is the reference: every fast path here is tested byte for byte against pymavlink's
encoder and parser (tests/test_mavlink_wire.py). Whatever is not here (the emulator's
telemetry, commands, parameters) is encoded and parsed by pymavlink itself.
"""
