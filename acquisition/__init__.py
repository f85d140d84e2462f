"""acquisition: simulated devices (6R ISL with potentiometers, six-axis load cell), a simulated
specimen and the paper's test protocol, written to MCAP. This stage owns the recording format
(:mod:`acquisition.recording_format`, documented in ``recordings/README.md``)."""
