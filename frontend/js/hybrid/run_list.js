// The past hybrid runs (GET /api/hybrid/runs, newest first, in pages), each with a button
// that opens it.

import { clear, h } from "../core/dom.js";

const RUNS_PAGE = 20;

function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "–";
}

/**
 * The "Hybrid runs" panel.
 * @param {object} ctx the shell's context (api)
 * @param {(run: object) => void} onOpen called with the run chosen
 * @param {(what: string, error: Error) => void} fail reports a failed request
 * @returns {{element: HTMLElement, refresh(): Promise<object[]>, select(id: number|null): void}}
 */
export function runList(ctx, onOpen, fail) {
  let offset = 0;
  let selected = null;
  const box = h("div", { class: "runs-box" });
  const pager = h("div", { class: "run-actions" });

  /** Show the current page of runs; resolves to them. */
  async function refresh() {
    let runs;
    try {
      runs = await ctx.api.get(`/api/hybrid/runs?offset=${offset}&limit=${RUNS_PAGE}`);
    } catch (error) {
      fail("hybrid runs", error);
      return [];
    }
    const rows = runs.map((run) => h("tr", { "aria-selected": String(selected === run.id) },
      h("td", { class: "num" }, String(run.id)),
      h("td", { class: "text" }, run.name || "–"),
      h("td", { class: "text", dataset: { status: run.status } }, run.status),
      h("td", { class: "num" }, `${run.step} / ${run.total_steps}`),
      h("td", { class: "text" }, when(run.created_at)),
      h("td", null, h("button", { type: "button", class: "small hybrid-open-run", dataset: { run: String(run.id) },
        "aria-label": `Open hybrid run ${run.id}`, onclick: () => onOpen(run) }, "Open"))));
    clear(box).append(runs.length
      ? h("table", { class: "steps", id: "hybrid-runs" },
        h("thead", null, h("tr", null, ...["run", "model", "status", "steps", "created", ""].map((t, i) =>
          h("th", { scope: "col", class: i === 0 || i === 3 ? "" : "text" }, t)))),
        h("tbody", null, ...rows))
      : h("p", { class: "muted" }, offset ? "No older runs." : "No hybrid runs yet."));
    clear(pager).append(
      h("button", { type: "button", class: "small", disabled: offset === 0,
        onclick: () => { offset = Math.max(0, offset - RUNS_PAGE); refresh(); } }, "Newer"),
      h("button", { type: "button", class: "small", disabled: runs.length < RUNS_PAGE,
        onclick: () => { offset += RUNS_PAGE; refresh(); } }, "Older"));
    return runs;
  }

  const element = h("section", { class: "chart-panel", id: "hybrid-run-list" },
    h("div", { class: "chart-panel-head" }, h("h3", null, "Hybrid runs"),
      h("button", { type: "button", class: "small", id: "hybrid-refresh", onclick: () => refresh() }, "Refresh")),
    box, pager);
  return {
    element,
    refresh,
    select(id) {
      selected = id;
      box.querySelectorAll("button.hybrid-open-run").forEach((button) => {
        button.closest("tr").setAttribute("aria-selected", String(Number(button.dataset.run) === id));
      });
    },
  };
}
