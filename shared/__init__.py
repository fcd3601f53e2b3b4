"""What both stations and the tools share, in layers; a module imports only its own layer or lower.

    foundation  config.py, histogram.py, side.py
    model/      the arm, the laws, the signals
    protocol/   wire, link, channel, clock, handshake; ros2/ (ROS 2 messages, rmw_zenoh's names)
    core/       coupling, safety, scenario, station, metrics, trace, ...
    runtime/    pacing, transport, daemon, telemetry, ...

Nothing here imports ``local_station``, ``remote_station`` or ``tools``, and no modules import each
other in a loop anywhere, function-level imports included (tests/test_lifecycle.py checks both).
"""
