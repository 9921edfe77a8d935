// The live event log: the audit log (GET /api/events, polled, newest first) merged with
// what the telemetry shows as it happens (phase changes, limits latched and cleared).

import { clear, h } from "../core/dom.js";

const MAX_ENTRIES = 200;

export class EventLog {
  constructor(root) {
    this.root = root;
    this.entries = [];
    this.seen = new Set();
    this.list = h("ol", { class: "event-log", "aria-live": "polite" });
    root.append(this.list);
  }

  /** Add audit events (EventPublic: id, time, kind, message), any order, each once. */
  addAudit(events) {
    let added = false;
    for (const e of events) {
      if (this.seen.has(e.id)) continue;
      this.seen.add(e.id);
      this.entries.push({ time: new Date(e.time), kind: e.kind, message: e.message, source: "audit" });
      added = true;
    }
    if (added) this.render();
  }

  /** Add an entry seen in the telemetry now. */
  addLive(kind, message) {
    this.entries.push({ time: new Date(), kind, message, source: "live" });
    this.render();
  }

  /** The newest audit time seen (for `since`), or null. */
  newestAudit() {
    let newest = null;
    for (const e of this.entries) if (e.source === "audit" && (!newest || e.time > newest)) newest = e.time;
    return newest;
  }

  render() {
    this.entries.sort((a, b) => b.time - a.time);
    this.entries.length = Math.min(this.entries.length, MAX_ENTRIES);
    clear(this.list);
    for (const e of this.entries) {
      this.list.append(h("li", { class: `event event-${e.source}`, dataset: { kind: e.kind } },
        h("time", { datetime: e.time.toISOString() }, e.time.toLocaleTimeString()),
        h("span", { class: "event-kind" }, e.kind), h("span", { class: "event-message" }, e.message)));
    }
  }
}
