// Where each substructure of a hybrid model runs, in words, from the model file's
// substructures (backend/hybrid/model_file.py): numerical ones are computed here; an
// experimental one's site is an in-process simulated box (the station's own box stays
// idle), a box of this station (box A, the one box of a station of one, unnamed; B and C
// by their id), or a remote site by host, port and protocol.

import { h } from "../core/dom.js";

/** Where substructure `sub` runs: "this station's box", "this station's box B", "remote site host:port (text protocol)", … */
export function siteText(sub) {
  if (sub?.kind === "numerical") return `computed here (${sub.specimen?.kind ?? "numerical"} model)`;
  const site = sub?.site ?? {};
  if (site.kind === "simulated") {
    return `in-process simulated box (${site.preset ?? "fifth-scale-left"}; the station's box stays idle)`;
  }
  if (site.kind === "local") return site.box && site.box !== "A" ? `this station's box ${site.box}` : "this station's box";
  if (site.kind === "text" || site.kind === "binary") return `remote site ${site.host}:${site.port} (${site.kind} protocol)`;
  return `unknown site ${JSON.stringify(site.kind ?? null)}`;
}

/** Whether a model moves a box of this station (an experimental substructure on a local site). */
export function movesStationBox(model) {
  return (model?.substructures ?? []).some((sub) => sub?.kind === "experimental" && sub.site?.kind === "local");
}

/**
 * The list of where each substructure runs (`<ul class="hybrid-sites">`), or a line saying
 * that everything is computed; empty for no model.
 * @param {object|null} model the model document
 * @param {string} id the list's element id
 */
export function sitesList(model, id) {
  if (!model) return h("ul", { id, class: "hybrid-sites" });
  const subs = Array.isArray(model.substructures) ? model.substructures : [];
  if (!subs.length) {
    return h("ul", { id, class: "hybrid-sites" },
      h("li", { dataset: { site: "none" } }, "all numerical: no box moves"));
  }
  return h("ul", { id, class: "hybrid-sites" }, subs.map((sub) => h("li", {
    dataset: { substructure: String(sub?.name ?? ""), site: sub?.kind === "numerical" ? "numerical" : String(sub?.site?.kind) },
  }, h("strong", null, String(sub?.name ?? "?")), `: ${siteText(sub)}`)));
}
