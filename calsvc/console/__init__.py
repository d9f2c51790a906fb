"""``calsvc console``: the operator console in the browser (optional extra ``calsvc[console]``).

A separate process, a zenoh client of the mesh like the CLI: it serves a web app (Starlette on
uvicorn) with the cells, live campaigns, the campaign list and finished results, controls for
operators, an e-stop for everyone signed in, and server-sent events for live updates.
"""
