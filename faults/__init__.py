"""auvswarm.faults: the imperfect sea and the imperfect processes. Pure, seeded models;
the world and the engines apply them. Their parameters are declared and checked with
``bus.declare`` (an invalid one: ``bus.declare.FieldError``, "<field path>: expected X, found Y").

- ``acoustics`` link physics: Thorp, Stojanovic path loss, Urick noise, SNR, BPSK, PER
- ``channel``   ``ChannelParams`` and ``AcousticChannel`` (schedule, send, deliver, history)
- ``process``   ``ProcessFault``, ``ProcessSchedule`` and the state machine every engine
  follows (``RULES``, ``ProcessState.apply``: kill, freeze, thaw, restart, reports)
"""
