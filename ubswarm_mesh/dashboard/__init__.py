"""The operator dashboard (``ubswarm dashboard``): a swarm view folded from Zenoh, served to browsers.

:mod:`.state` (pure: messages -> robots, missions, rounds, events), :mod:`.fanout`
(pure: coalescing and bounded per-client queues), :mod:`.server` (the Zenoh
session and the Starlette app; needs the ``dashboard`` extra), ``static/`` (the page).
"""
