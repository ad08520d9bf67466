"""The op types and ephemeral kinds of the protocol, one module per group.

Importing this package registers them all in :mod:`session.optype`. A new group of op types is
a module here with an ``OP_TYPES`` tuple (and ``EPHEMERAL_KINDS`` if it has any), listed below.
"""

from session.optype import register
from session.optypes import lesson, marks, motion, nodes, people, presence, timeline, volumes

for _group in (nodes, timeline, marks, people, volumes, motion, lesson):
    register(*_group.OP_TYPES)
register(*presence.EPHEMERAL_KINDS)
