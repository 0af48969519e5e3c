"""Contracts between the parts of uwb-swarm and the outside world.

- :mod:`protocol.types`: the values every part shares (a range measurement).
- :mod:`protocol.logs`: the interchange files (range logs, truth, labels, estimates).
- :mod:`protocol.messages`, :mod:`protocol.codec`, :mod:`protocol.keys`: the Zenoh wire contract.
"""
