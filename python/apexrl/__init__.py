"""apexrl: your own environment in an apex run.

``serve(make_env, num_envs=N, name=NAME)`` serves any env with gymnasium's ``reset`` and
``step`` and ``Box`` spaces (a ``gymnasium.Env`` or ``gymnasium.vector`` env, a simulator of your own, a ROS 2 node
wrapped in that interface) to an apex actor on this host, which trains on it with
``apex train --env ext:NAME`` (or joins a run elsewhere with ``apex-actor --connect …
--env ext:NAME``). The README's "Your own environment" has the whole example.
"""

from .protocol import VERSION as PROTOCOL_VERSION
from .batch import SafetyStop
from .server import serve

__all__ = ["serve", "SafetyStop", "PROTOCOL_VERSION"]
