// The past hybrid runs (GET /api/hybrid/runs, newest first, in pages), each with a button
// that opens it. A run followed elsewhere on the page updates its row as it goes
// (update), and the list is fetched again every ACTIVE_REFRESH_MS while a listed run has
// not ended (IDLE_REFRESH_MS otherwise, for runs others create), the page visible, so
// steps and statuses never go stale.

import { clear, h } from "../core/dom.js";

const RUNS_PAGE = 20;
const ACTIVE_REFRESH_MS = 2000;
const IDLE_REFRESH_MS = 15000;
const ENDED = new Set(["done", "aborted", "failed"]);

function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "–";
}

/**
 * The "Hybrid runs" panel.
 * @param {object} ctx the shell's context (api)
 * @param {(run: object) => void} onOpen called with the run chosen
 * @param {(what: string, error: Error) => void} fail reports a failed request
 * @returns {{element: HTMLElement, refresh(): Promise<object[]>, select(id: number|null): void,
 *   update(run: object): void, close(): void}}
 */
export function runList(ctx, onOpen, fail) {
  let offset = 0;
  let selected = null;
  let timer = 0;
  let closed = false;
  let fetching = 0;          // increments per refresh: an older answer never replaces a newer one
  const box = h("div", { class: "runs-box" });
  const pager = h("div", { class: "run-actions" });

  /** Show the current page of runs; resolves to them. */
  async function refresh() {
    const token = ++fetching;
    clearTimeout(timer);
    let runs;
    try {
      runs = await ctx.api.get(`/api/hybrid/runs?offset=${offset}&limit=${RUNS_PAGE}`);
    } catch (error) {
      fail("hybrid runs", error);
      schedule(true);
      return [];
    }
    if (closed || token !== fetching) return runs;
    const rows = runs.map((run) => h("tr", { "aria-selected": String(selected === run.id), dataset: { run: String(run.id) } },
      h("td", { class: "num" }, String(run.id)),
      h("td", { class: "text" }, run.name || "–"),
      h("td", { class: "text run-status", dataset: { status: run.status } }, run.status),
      h("td", { class: "num run-steps" }, `${run.step} / ${run.total_steps}`),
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
    schedule(runs.some((run) => !ENDED.has(run.status)));
    return runs;
  }

  /** Fetch the list again, soon while `active` (a listed run has not ended); hidden, only look again later. */
  function schedule(active) {
    clearTimeout(timer);
    if (closed) return;
    timer = setTimeout(() => (document.hidden ? schedule(active) : refresh()),
      active ? ACTIVE_REFRESH_MS : IDLE_REFRESH_MS);
  }

  /** The row of `run` (the server's latest view of it, e.g. from the page's follower) brought up to date. */
  function update(run) {
    const row = box.querySelector(`tr[data-run="${run.id}"]`);
    if (!row) return;
    const status = row.querySelector(".run-status");
    status.textContent = run.status;
    status.dataset.status = run.status;
    row.querySelector(".run-steps").textContent = `${run.step} / ${run.total_steps}`;
  }

  const element = h("section", { class: "chart-panel", id: "hybrid-run-list" },
    h("div", { class: "chart-panel-head" }, h("h3", null, "Hybrid runs"),
      h("button", { type: "button", class: "small", id: "hybrid-refresh", onclick: () => refresh() }, "Refresh")),
    box, pager);
  return {
    element,
    refresh,
    update,
    close() {
      closed = true;
      clearTimeout(timer);
    },
    select(id) {
      selected = id;
      box.querySelectorAll("button.hybrid-open-run").forEach((button) => {
        button.closest("tr").setAttribute("aria-selected", String(Number(button.dataset.run) === id));
      });
    },
  };
}
