// Who is watching, for the status bar: a "who" disclosure beside the watcher count, for
// operators and admins (GET /api/watchers: each session with telemetry open, a user or an
// invitation's guest, and since when). Viewers see the count only.

import { clear, h } from "./dom.js";

function since(iso) {
  return new Date(iso).toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" });
}

/**
 * @param {object} api the REST wrapper
 * @param {object} session who is logged in
 * @returns {{element: HTMLElement, countChanged(count: number): void}}
 */
export function watcherList(api, session) {
  const list = h("ul", { id: "sb-watcher-list", class: "sb-watcher-list" });
  const element = h("details", { id: "sb-watchers-who", class: "sb-who", hidden: !session.isOperator() },
    h("summary", { title: "Who is watching, since when" }, "who"), list);
  let count = null;

  async function refresh() {
    let watchers;
    try {
      watchers = await api.get("/api/watchers");
    } catch {
      return;               // the banner says when the server is away; the next change tries again
    }
    clear(list).append(...watchers.map((watcher) => h("li", { dataset: { kind: watcher.kind } },
      h("span", { class: "sb-watcher-who" }, watcher.who), " ",
      h("span", { class: "muted" }, `${watcher.kind === "invitation" ? "by invitation" : "user"}, since `
        + since(watcher.since)))));
  }

  element.addEventListener("toggle", () => {
    if (element.open) refresh();
  });
  return {
    element,
    countChanged(next) {
      element.hidden = !session.isOperator();
      if (next === count) return;
      count = next;
      if (element.open) refresh();
    },
  };
}
