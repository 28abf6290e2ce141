// The OpenAPI document as a plain list (FastAPI's own docs pages load scripts from a CDN).
"use strict";
document.addEventListener("DOMContentLoaded", async () => {
  const spec = await api("/api/openapi.json");
  const out = [el("h2", {}, spec.info.title + " " + spec.info.version), el("p", {}, spec.info.description || "")];
  for (const [path, ops] of Object.entries(spec.paths)) {
    for (const [method, op] of Object.entries(ops)) {
      const params = (op.parameters || []).map((p) => p.name + " (" + p.in + (p.required ? ", required" : "") + ")");
      const body = op.requestBody ? Object.keys(op.requestBody.content || {}).join(", ") : "";
      out.push(el("div", { class: "panel" }, el("b", {}, method.toUpperCase() + " "), el("code", {}, path),
        " — " + (op.summary || ""), op.description ? el("div", { class: "muted" }, op.description) : null,
        params.length ? el("div", {}, "parameters: " + params.join(", ")) : null,
        body ? el("div", {}, "body: " + body) : null,
        el("div", { class: "muted" }, "responses: " + Object.keys(op.responses || {}).join(", "))));
    }
  }
  document.getElementById("paths").replaceChildren(...out);
  window.__machdr.ready = true;
});
