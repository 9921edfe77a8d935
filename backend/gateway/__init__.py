"""The tele-operation gateway (DESIGN §2, §7; report §5.4.3).

A separate process, ``python -m backend.gateway``, that listens for remote
hybrid-simulation coordinators (the LBCB text protocol, the OpenSees/OpenFresco
binary protocol), validates what they send and forwards accepted commands to the
backend's internal interface under a gateway identity (``remote_box``). It never
talks to the control worker.
"""
