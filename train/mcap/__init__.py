"""MCAP logs of deployments, viewable in Foxglove (what a log holds: train/mcap/logger.py).

wire.py    the wire format: the project's protobuf messages (truss.SectionState, RingState,
           LatchEvent), the fixed-layout record templates and SceneEncoder for foxglove
           scenes, frame transforms, MCAP_MAGIC, package_versions
replay.py  kernel re-runs: the latch inside a control step recomputed from the state at its
           start (section_latch_in_step, ring_latch_in_step; truss-mcap summary uses them)
reader.py  a log read back: channels, counts, metadata, states, and every latch recomputed from
           the states (truss-mcap summary), the attached Foxglove layout (truss-mcap layout)
layout.py  the Foxglove layouts (assets/foxglove/): the "foxglove" metadata record and the
           foxglove-layout.json attachment every log carries
logger.py  the loggers: LoggerBase (file, channels, metadata, chunk flushing, SIGINT held
           during a write), SectionLogger and RingLogger, each with on_step(frame) taking an
           envs.frames.StepFrame
"""
