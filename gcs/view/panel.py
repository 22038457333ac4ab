"""The companion page: Rerun's web viewer (an iframe) beside a plain status table that any
browser, script or test can read (``/status.json``; ``/?no-viewer`` shows the table alone),
served on 127.0.0.1 by the standard library. Nothing on the page is fetched from outside this
machine."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>ModQuad-Vi live view</title>
<style>
body { margin: 0; font: 13px sans-serif; display: flex; height: 100vh; }
#viewer { flex: 1; border: 0; }
#side { width: 360px; overflow: auto; padding: 6px; background: #f4f4f4; }
table { border-collapse: collapse; width: 100%; }
td, th { border-bottom: 1px solid #ccc; padding: 1px 4px; text-align: left; }
.lost { color: #b00; font-weight: bold; }
</style></head>
<body>
<iframe id="viewer"></iframe>
<div id="side">
<div id="step">step: -</div>
<div id="counts">docks 0, collisions 0</div>
<div id="source"></div>
<table><thead><tr><th>id</th><th>phase</th><th>link</th><th>x</th><th>y</th><th>z</th></tr></thead>
<tbody id="modules"></tbody></table>
<h4>events</h4><ul id="events"></ul>
</div>
<script>
// ?no-viewer: the table alone (Rerun's viewer draws in software on a machine with no GPU and
// can take a whole core; scripts and tests that read the table need none of it).
if (new URLSearchParams(location.search).has("no-viewer")) {
  document.getElementById("viewer").remove();
} else {
  document.getElementById("viewer").src = "__VIEWER__";
}
async function refresh() {
  try {
    const s = await (await fetch("status.json", {cache: "no-store"})).json();
    document.getElementById("step").textContent = s.step === null ? "step: -" :
      (s.step === 0 ? "staging" : "step " + s.step) + ": " + s.step_done + "/" + s.step_total;
    document.getElementById("counts").textContent =
      "docks " + s.docks + (s.docks_planned === null ? "" : "/" + s.docks_planned) + ", collisions " + s.collisions + ", sim t " +
      (s.sim_time === null ? "-" : s.sim_time.toFixed(1)) + " s";
    const body = document.getElementById("modules");
    body.replaceChildren(...s.modules.map(m => {
      const tr = document.createElement("tr");
      tr.dataset.id = m.id; tr.dataset.source = m.source;
      for (const v of [m.id, m.phase || "-", m.link, m.x, m.y, m.z]) {
        const td = document.createElement("td");
        td.textContent = (typeof v === "number") ? (Number.isInteger(v) ? v : v.toFixed(2)) : v;
        tr.appendChild(td);
      }
      if (m.link === "LOST") tr.className = "lost";
      return tr;
    }));
    const sources = [...new Set(s.modules.map(m => m.source))].join(", ");
    document.getElementById("source").textContent = "positions: " + (sources || "-");
    const ev = document.getElementById("events");
    ev.replaceChildren(...s.events.slice().reverse().map(t => {
      const li = document.createElement("li"); li.textContent = t; return li; }));
  } catch (e) { /* the view is stopping */ }
}
setInterval(refresh, 500); refresh();
</script></body></html>
"""


class StatusPanel:
    """Serves the page at ``/`` and ``status()`` at ``/status.json``."""

    def __init__(
        self, status: Callable[[], dict[str, Any]], viewer_url: str, host: str, port: int = 0
    ) -> None:
        page = PAGE.replace("__VIEWER__", viewer_url).encode()

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                path = self.path.split("?")[0]
                if path in ("/", "/index.html"):
                    body, kind = page, "text/html; charset=utf-8"
                elif path == "/status.json":
                    body, kind = json.dumps(status()).encode(), "application/json"
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: Any) -> None:  # quiet: the page polls twice a second
                pass

        self._server = ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self.url = f"http://{host}:{self._server.server_address[1]}/"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=2.0)
