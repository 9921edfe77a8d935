// Hybrid simulation: create a run from a shipped example or a model file, start,
// pause, resume and abort it, follow its progress, open past runs, and plot a run's step
// records while it runs and once it has ended (the report's Figs. 8.4-8.9).

import { h } from "../core/dom.js";
import { RollingStore } from "../charts/rolling_store.js";
import { HybridPlots } from "../hybrid/plots.js";
import { runForm } from "../hybrid/run_form.js";
import { runList } from "../hybrid/run_list.js";
import { runPanel } from "../hybrid/run_panel.js";
import { ENDED, RunFollower } from "../hybrid/run_follower.js";
import { channelGroups, stepRow, storeColumns } from "../hybrid/step_channels.js";

const MAX_PLOTTED_STEPS = 20000;     // a longer run's plots show its newest steps

/**
 * Mount the hybrid page into ``root``; returns ``{ unmount() }``.
 * @param {HTMLElement} root
 * @param {object} ctx the shell's context (api, units, session, toast)
 */
export function mount(root, ctx) {
  const { api, units, toast } = ctx;
  let unmounted = false;
  let opening = 0;             // increments per opened run: a slow answer never shows over a newer run
  let open = null;             // {run, follower, plots} of the run shown
  const plotsBox = h("div", { class: "archive-grid hybrid-plots", id: "hybrid-plots" },
    h("p", { class: "muted" }, "Create a run or open one to see its plots."));

  function fail(what, error) {
    // The server away (status 0) or the session ended (401): the shell says so once.
    if (!unmounted && error.status !== 0 && error.status !== 401) toast(`${what}: ${error.message}`, "error");
  }

  const form = runForm(ctx, (run) => {
    openRun(run);
    list.refresh();
  });
  const panel = runPanel(ctx, (run) => {
    if (open && run.id === open.run.id) {
      panel.show(run);
      open.follower.poll();
    }
    list.refresh();
  });
  const list = runList(ctx, (run) => openRun(run), fail);
  root.append(h("div", { class: "hybrid-page" },
    h("div", { class: "hybrid-top" }, form.element, panel.element, list.element),
    plotsBox));

  function closeRun() {
    if (!open) return;
    open.follower?.stop();
    open.plots?.destroy();
    open = null;
  }

  async function openRun(run) {
    const token = ++opening;
    closeRun();
    open = { run, follower: null, plots: null };
    list.select(run.id);
    panel.show(run);
    let model;
    try {
      model = await api.get(`/api/hybrid/runs/${run.id}/model`);
    } catch (error) {
      fail(`run ${run.id}'s model`, error);
      return;
    }
    if (unmounted || token !== opening) return;
    panel.showSites(model);
    const groups = channelGroups({ dofs: run.dofs, ...model });
    const rows = Math.min(Math.max(2, run.total_steps), MAX_PLOTTED_STEPS);
    const store = new RollingStore(storeColumns(groups), rows);
    open.plots = new HybridPlots(plotsBox, { store, groups, units, bounds: model.continuous?.bounds ?? null });
    let lastError = "";         // a failure repeated at every poll is shown once, until steps come again
    open.follower = new RunFollower(api, run.id, {
      onRun(latest) {
        if (token !== opening) return;
        const changed = latest.status !== open.run.status;
        open.run = latest;
        panel.show(latest);
        list.update(latest);
        if (changed) list.refresh();
      },
      onSteps(records) {
        if (token !== opening) return;
        lastError = "";
        for (const record of records) store.push(stepRow(groups, record));
        open.plots.update();
      },
      onError(error) {
        if (error.message !== lastError) fail(`run ${run.id}`, error);
        lastError = error.message;
      },
    });
  }

  async function start() {
    const runs = await list.refresh();
    // Show the newest run when it has not ended: the one someone is running now.
    if (!unmounted && !open && runs.length && !ENDED.has(runs[0].status)) openRun(runs[0]);
  }

  start();
  const offUnits = units.onChange(() => open?.plots?.render());
  return {
    unmount() {
      unmounted = true;
      offUnits();
      closeRun();
      form.close();
      panel.close();
      list.close();
      root.replaceChildren();
    },
  };
}
