"""acquisition: simulated devices (6R ISL with potentiometers, six-axis load cell), a simulated
specimen, the paper's test protocol and the run engine that hands the records to a sink. The
recordings stage (:mod:`recordings`) writes them to MCAP (``kneerig simulate``)."""
