"""The web dashboard: fleet, tuning, monitoring and history pages over the cloud's history,
with live updates bridged from Zenoh and a JSON API (``/api``, OpenAPI at ``/api/openapi.json``).

Modules: ``app`` (FastAPI application), ``views`` (the documents it serves), ``live`` (Zenoh →
server-sent events), ``actions`` (approve / capture forwarded to agents, request log),
``figures`` (the report's plots on demand), ``component`` (inside ``machdr-cloud run``), ``cli``
(``machdr-cloud dashboard``). Nothing heavy is imported here.
"""
