"""The console's HTML: a shell per page, filled and kept live by static/console.js.

Everything is escaped here; there is no inline script or style (the Content-Security-Policy allows
only the console's own files). Controls are rendered for operators only: a viewer's page has none.
"""

from __future__ import annotations

from html import escape
from typing import Any

from calsvc.console.auth import Session


def _attrs(data: dict[str, str]) -> str:
    return "".join(f' data-{k}="{escape(v)}"' for k, v in data.items())


def layout(title: str, body: str, session: Session | None, page: str, data: dict[str, str] | None = None,
           crumbs: list[tuple[str, str]] | None = None) -> str:
    data = dict(data or {})
    head = ""
    if session is not None:
        data["role"] = session.role
        nav = " &rsaquo; ".join(f'<a href="{escape(h)}">{escape(t)}</a>' if h else escape(t)
                                for t, h in [("Cells", "/"), *(crumbs or [])])
        scope = data.get("cell")
        label = "E-STOP" if scope else "E-STOP ALL CELLS"
        conn = ('<span id="conn" class="conn" title="live updates">&#9679;</span>'
                if page in ("cells", "campaigns", "campaign") else "")
        head = f"""<header class="bar">
<nav class="crumbs">{nav}</nav>
<div class="who">{conn}
{escape(session.user)} <span class="role role-{session.role}">{session.role}</span>
<form method="post" action="/logout" class="inline"><input type="hidden" name="csrf" value="{escape(session.csrf)}">
<button type="submit" class="link">Sign out</button></form></div>
<button id="estop" class="estop" type="button" title="stop the robot{'' if scope else 's of every cell'} now">
{label}</button>
</header>"""
    csrf = f'<meta name="csrf" content="{escape(session.csrf)}">' if session is not None else ""
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{escape(title)} · calsvc console</title>{csrf}
<link rel="stylesheet" href="/static/console.css"><link rel="icon" href="/static/favicon.svg">
<script src="/static/console.js" defer></script></head>
<body data-page="{page}"{_attrs(data)}>{head}
<main><h1>{escape(title)}</h1>{body}</main>
<div id="toast" role="status" aria-live="polite"></div>
</body></html>"""


def login(error: str, token: str, next_url: str) -> str:
    err = f'<p class="error" id="login-error">{escape(error)}</p>' if error else ""
    body = f"""{err}<form method="post" action="/login" class="card signin">
<input type="hidden" name="csrf" value="{escape(token)}"><input type="hidden" name="next" value="{escape(next_url)}">
<label>User <input name="user" id="user" autocomplete="username" required autofocus></label>
<label>Password <input name="password" id="password" type="password" autocomplete="current-password" required></label>
<button type="submit" id="signin">Sign in</button></form>"""
    return layout("Sign in", body, None, "login")


def cells(session: Session) -> str:
    body = """<p class="hint">Every cell alive on the mesh, its state and its devices. Live.</p>
<div id="cells" class="cells"><p class="muted">asking the mesh&hellip;</p></div>"""
    return layout("Cells", body, session, "cells")


START_FORM = """<details class="card start" open><summary>Start a campaign</summary>
<form id="start-form" class="grid">
<label>Plan <select name="plan" id="plan">
<option value="motta">Motta: five cubes in the workspace</option>
<option value="random">random joint poses</option>
<option value="file">pose file (CSV q1..qN[,set][,region])</option></select></label>
<label>Poses (random) <input name="count" type="number" min="1" value="100"></label>
<label>Validation poses <input name="validation" type="number" min="0" value="30"></label>
<label>Seed <input name="seed" type="number" value="0"></label>
<label>Pose file <input name="poses" id="poses" type="file" accept=".csv,text/csv"></label>
<label>Verification targets (random) <input name="verify" type="number" min="0" value="0"></label>
<label>Verification targets file <input name="targets" id="targets" type="file" accept=".csv,text/csv"></label>
<label>ISO 9283 pose test, cycles <input name="iso9283" type="number" min="1" placeholder="none"></label>
<label>Name <input name="name" maxlength="200" placeholder="optional"></label>
<label class="check"><input name="identify" type="checkbox" checked> identify and validate at the end</label>
<button type="submit" id="start">Start</button></form></details>"""


def campaigns(session: Session, cell: str) -> str:
    form = START_FORM if session.role == "operator" else ""
    body = f"""<section id="cell-state" class="card"></section>{form}
<h2>Campaigns</h2><table class="list"><thead><tr><th>campaign</th><th>name</th><th>status</th><th>reason</th>
<th>poses</th><th>validation after</th><th>updated</th></tr></thead><tbody id="campaigns"></tbody></table>"""
    return layout(f"Cell {cell}", body, session, "campaigns", {"cell": cell}, [(cell, "")])


def campaign(session: Session, cell: str, cid: str) -> str:
    operator = session.role == "operator"
    controls = """<div class="controls" id="controls">
<button type="button" id="pause" data-verb="pause">Pause</button>
<button type="button" id="resume" data-verb="resume">Resume</button>
<button type="button" id="abort" data-verb="abort" class="danger">Abort</button></div>""" if operator else ""
    body = f"""<section class="card live">
<div class="status-line"><span id="status" class="badge">&hellip;</span> <span id="reason"></span></div>
<div class="progress"><div id="bar" class="fill"></div></div>
<p><strong id="progress-text">0/0</strong> poses done: <span id="counts"></span></p>{controls}
<p id="results-link" hidden><a href="/cells/{escape(cell)}/campaigns/{escape(cid)}/results">Results and report &rarr;</a></p>
</section>
<section class="card"><h2>Position error</h2>
<p class="hint">Nominal model on the calibration poses measured so far (instrument frame registered), after each
pose; after identification, the calibrated model on each pose set.</p>
<svg id="chart" class="chart" viewBox="0 0 800 290" role="img" aria-label="position error per pose"></svg>
<table class="list"><thead><tr><th>set</th><th></th><th>mean (mm)</th><th>max (mm)</th><th>n</th></tr></thead>
<tbody id="errors"></tbody></table></section>
<section class="card"><h2>Device faults</h2><ul id="faults" class="faults"><li class="muted">none</li></ul>
<div id="devices"></div></section>
<section class="card"><h2>Skipped poses</h2><table class="list"><thead><tr><th>pose</th><th>set</th><th>region</th>
<th>reason</th></tr></thead><tbody id="skipped"></tbody></table></section>"""
    return layout(f"Campaign {cid}", body, session, "campaign", {"cell": cell, "campaign": cid},
                  [(cell, f"/cells/{cell}"), (cid, "")])


def results(session: Session, cell: str, info: Any, files: dict[str, bool], report: str | None, note: str,
            stats_html: str) -> str:
    base = f"/cells/{escape(cell)}/campaigns/{escape(info.id)}"
    links = []
    for name, present in files.items():
        if present:
            links.append(f'<li><a href="{base}/files/{name}" download="{escape(info.id)}-{name}">{name}</a></li>')
        else:
            links.append(f'<li class="muted">{name}: not available</li>')
    frame = (f'<iframe id="report" class="report" src="{escape(report)}" title="calibration report"></iframe>'
             if report else "")
    body = f"""<section class="card"><p><span class="badge status-{escape(info.status)}">{escape(info.status)}</span>
{escape(info.reason)} &middot; {info.measured} measured, {info.skipped} skipped of {info.total}</p>
{stats_html}<h2>Downloads</h2><ul class="downloads" id="downloads">{''.join(links)}</ul>
{f'<p class="note">{escape(note)}</p>' if note else ''}
{f'<p><a href="{escape(report)}" target="_blank" rel="noopener">Open the report on its own</a></p>' if report else ''}
</section>{frame}"""
    return layout(f"Results of {info.id}", body, session, "results", {"cell": cell, "campaign": info.id},
                  [(cell, f"/cells/{cell}"), (info.id, f"/cells/{cell}/campaigns/{info.id}"), ("results", "")])


def error(session: Session | None, title: str, message: str) -> str:
    return layout(title, f'<p class="error">{escape(message)}</p>', session, "error")
