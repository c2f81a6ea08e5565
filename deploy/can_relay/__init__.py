"""A CAN bus shared between processes, for hosts without a kernel vcan.

python-can's ``remote`` interface (python-can-remote's client) connects to it
unchanged; see :mod:`deploy.can_relay.core` for the protocol and
:mod:`deploy.can_relay.server` for why it exists next to the stock server.
"""
