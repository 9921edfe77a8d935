// The Station page: the station's boxes at a glance (GET /api/station once a second): one
// card per box (station/box_card.js: preset, placement, worker, phase, pressure, fault and
// the station hold, pose, loads, its own E-STOP), who holds control, the station clock's
// tick, the hold-all policy (an admin switches it), the reset of every box's faults, and the
// station step (station/step_form.js).

import { h } from "../core/dom.js";
import { actionButton, errorSlot } from "../control/ui.js";
import { boxCard } from "../station/box_card.js";
import { holdPolicy } from "../station/hold_policy.js";
import { stepForm } from "../station/step_form.js";

const REFRESH_MS = 1000;

export function mount(root, ctx) {
  const { api, units, station, toast } = ctx;
  let timer = 0;
  let stopped = false;
  let cards = new Map();
  let layout = "";          // the box ids the cards were built for
  let built = null;         // {page, cardsBox, form, policy, facts}

  const resetSlot = errorSlot();
  async function resetAll() {
    const answer = await api.post("/api/station/reset");
    toast(`Faults reset on ${Object.keys(answer.result).join(", ")}: only moves back inside the limits until clear`,
      "info");
    refresh();
  }

  function build() {
    const fact = (label, id) => h("div", { class: "sb-item" }, h("span", { class: "sb-label" }, label),
      h("span", { class: "sb-value", "data-testid": id }, "–"));
    const facts = {
      name: fact("Station", "station-name"), holder: fact("Control", "station-holder"),
      clock: fact("Clock", "station-clock"), tick: fact("Tick", "station-tick"),
      specimen: fact("Specimen", "station-specimen"),
    };
    const policy = holdPolicy(ctx, refresh);
    const form = stepForm(ctx, () => refresh());
    const reset = actionButton("Reset every box", resetAll, resetSlot, { className: "small" });
    reset.dataset.testid = "station-reset";
    const cardsBox = h("div", { class: "station-cards" });
    const page = h("div", { class: "station-page" },
      h("section", { class: "panel station-head" },
        h("div", { class: "station-facts" }, Object.values(facts), reset), policy.element, resetSlot),
      cardsBox, form.element);
    root.replaceChildren(page);
    cards = new Map();
    layout = "";
    built = { page, cardsBox, form, policy, facts };
  }

  function showFacts(overview) {
    const { facts } = built;
    const me = ctx.session.user?.username;
    const count = overview.boxes.length;
    facts.name.lastChild.textContent = `${overview.name} · ${count} box${count > 1 ? "es" : ""}`;
    facts.holder.lastChild.textContent = overview.holder === null ? "nobody"
      : overview.holder === me ? `you (${me})` : overview.holder;
    facts.clock.lastChild.textContent = overview.clock;
    facts.tick.lastChild.textContent = overview.tick === null ? "– (each box its own clock)" : String(overview.tick);
    facts.specimen.lastChild.textContent = overview.specimen === null ? "each box its own"
      : `${overview.specimen.kind}${overview.coupled ? " (coupled)" : ""}`;
  }

  function showCards(overview) {
    const ids = overview.box_states.map((s) => s.id).join();
    if (ids !== layout) {
      layout = ids;
      cards = new Map(overview.box_states.map((s) => [s.id, boxCard(ctx, s.id)]));
      built.cardsBox.replaceChildren(...[...cards.values()].map((card) => card.element));
    }
    overview.box_states.forEach((state) => cards.get(state.id).update(state));
  }

  let busy = false;          // a read under way: a refresh asked meanwhile follows it at once
  let again = false;

  async function refresh() {
    if (busy) {
      again = true;
      return;
    }
    busy = true;
    clearTimeout(timer);
    try {
      const overview = await api.get("/api/station");
      if (stopped) return;
      station.note(overview);
      ctx.session.setHolder(overview.holder);
      showFacts(overview);
      showCards(overview);
      built.policy.update(overview);
      built.form.update(overview);
      built.page.dataset.loaded = "true";
    } catch (error) {
      if (!stopped && error.status !== 0 && error.status !== 401) toast(`station: ${error.message}`, "error");
    }
    busy = false;
    if (stopped) return;
    if (again) {
      again = false;
      refresh();
    } else {
      timer = setTimeout(refresh, REFRESH_MS);
    }
  }

  build();
  refresh();
  // A change of unit system rebuilds the page: every label and typed value follows it.
  const offUnits = units.onChange(() => { build(); refresh(); });

  return {
    unmount() {
      stopped = true;
      clearTimeout(timer);
      offUnits();
      root.replaceChildren();
    },
  };
}
