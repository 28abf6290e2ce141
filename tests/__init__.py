"""The test suite, a package tree that mirrors the code: ``tests.agent`` tests ``machdr.agent``,
and so on; the folders at the top level test across packages (end to end, reliability, docs).

Helpers are imported by their full name from the checkout's root (``from tests.testkit import
wait_for``, ``from tests.agent.caphelp import write``); pytest puts the root on ``sys.path``
(``pythonpath`` in pyproject.toml), so no module changes ``sys.path`` itself.
"""
