// Remote control: whether the gateway's remote coordinators (UI-SimCor,
// OpenSees, OpenFresco) may drive the box, who holds it and which sessions are open
// (GET /api/gateway); whoever holds control enables or disables it
// (POST /api/gateway/remote-control). Disabling while a remote session holds the box
// holds it and ends that session's control.

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, panel } from "./ui.js";

const REFRESH_MS = 2000;

export function remotePanel(ctx) {
  const slot = errorSlot();
  const state = h("p", { class: "ctl-remote-state", role: "status", "data-testid": "ctl-remote-state" }, "–");
  const sessions = h("ul", { class: "ctl-remote-sessions", "data-testid": "ctl-remote-sessions" });
  let enabled = null;
  let timer = null;

  function show(report) {
    enabled = report.remote_control;
    const holder = report.holder ? ` · held by ${report.holder.session} from ${report.holder.client}` : "";
    state.textContent = `${enabled ? "Enabled" : "Disabled"}${holder}`;
    state.dataset.enabled = String(enabled);
    toggle.textContent = enabled ? "Disable remote control" : "Enable remote control";
    sessions.replaceChildren(...report.sessions.map((s) =>
      h("li", null, `${s.protocol || "session"} ${s.client || ""}${s.session ? ` · ${s.session}` : ""}`)));
  }

  async function refresh() {
    try {
      show(await ctx.api.get("/api/gateway"));
    } catch (error) {
      state.textContent = `Remote control: ${error.message}`;
    }
  }

  async function switchIt() {
    if (enabled === null) await refresh();
    if (!enabled) {
      const confirmed = await confirmAction({
        title: "Enable remote control?",
        details: ["the gateway's coordinator (UI-SimCor, OpenSees, OpenFresco) may then step the box "
          + "while you hold control", "disabling again holds the box and ends a remote session's control",
        "the e-stop still wins"],
        confirm: "Enable remote control",
      });
      if (!confirmed) return false;
    }
    const report = await ctx.api.post("/api/gateway/remote-control", { enabled: !enabled });
    show(report);
    ctx.toast(`remote control ${report.remote_control ? "enabled" : "disabled"}`, "info");
    return true;
  }

  const toggle = actionButton("Enable remote control", switchIt, slot, { className: "ctl-remote-toggle", kind: "remote" });
  const element = panel("Remote control", "ctl-remote", state, sessions,
    h("p", { class: "ctl-hint" }, "Lets the gateway's coordinator (text protocol, OpenSees/OpenFresco) step the box; the e-stop still wins."),
    buttons(toggle), slot);

  refresh();
  timer = setInterval(refresh, REFRESH_MS);
  return { element, update() {}, close() { clearInterval(timer); } };
}
