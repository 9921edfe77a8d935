// Viewer invitations (admin): create a time-limited link for a sponsor or collaborator to
// watch (viewer role, no account; optionally only while the open run lasts), copy it, see
// the invitations and their uses, revoke one. The backend audits every use
// (backend/services/invitations.py).

import { clear, h } from "../core/dom.js";

const HOURS = [[1, "1 h"], [8, "8 h"], [24, "24 h"], [72, "3 days"], [168, "1 week"]];

function when(iso) {
  return iso ? new Date(iso).toLocaleString() : "–";
}

export function mount(root, ctx) {
  const { api, session, toast } = ctx;
  let unmounted = false;

  const label = h("input", { id: "invite-label", type: "text", maxlength: 100, required: true,
    placeholder: "whom it is for, e.g. Sponsor (NSF)" });
  const hours = h("select", { id: "invite-hours" },
    ...HOURS.map(([value, text]) => h("option", { value: String(value), selected: value === 24 }, text)));
  const runOnly = h("input", { id: "invite-run-only", type: "checkbox" });
  const create = h("button", { type: "submit", id: "invite-create", dataset: { needs: "admin" } }, "Create link");
  const made = h("div", { id: "invite-made" });
  const listBox = h("div", { id: "invite-list" });

  root.append(h("div", { class: "invitations-page" },
    h("h2", null, "Viewer invitations"),
    h("p", { class: "muted" }, "A link lets someone watch (viewer role, read-only) without an account until it ",
      "expires or you revoke it. Send it over a channel you trust: whoever has it can watch."),
    h("form", { class: "chart-panel inline-form", id: "invite-form", onsubmit: (event) => { event.preventDefault(); add(); } },
      h("label", null, "For ", label), " ", h("label", null, "valid for ", hours), " ",
      h("label", null, runOnly, " only while the open run lasts"), " ", create),
    made,
    h("section", { class: "chart-panel" }, h("h3", null, "Invitations"), listBox)));

  function fail(what, error) {
    if (!unmounted && error.status !== 0 && error.status !== 401) toast(`${what}: ${error.message}`, "error");
  }

  async function add() {
    const body = { label: label.value.trim(), hours: Number(hours.value) };
    try {
      if (runOnly.checked) {
        const [run] = await api.get("/api/runs?limit=1");
        if (!run || run.stopped_at) {
          toast("No run is open: start one, or leave “only while the open run lasts” unticked", "error");
          return;
        }
        body.run_id = run.id;
      }
      const created = await api.post("/api/invitations", body);
      const link = h("input", { id: "invite-link", type: "text", readonly: true, value: created.link, size: 60 });
      const copy = h("button", { type: "button", onclick: async () => {
        try {
          await navigator.clipboard.writeText(created.link);
          toast("Link copied", "info");
        } catch {
          link.select();
        }
      } }, "Copy");
      clear(made).append(h("p", { class: "chart-panel" },
        `Link for ${created.invitation.label}, valid until ${when(created.invitation.expires_at)} `,
        "(shown once): ", link, " ", copy));
      label.value = "";
      await load();
    } catch (error) {
      fail("Invitation", error);
    }
  }

  async function revoke(invitation) {
    try {
      await api.post(`/api/invitations/${invitation.id}/revoke`);
      toast(`Invitation for ${invitation.label} revoked: its viewers are out`, "info");
      await load();
    } catch (error) {
      fail("Revoke", error);
    }
  }

  async function load() {
    if (!session.isAdmin()) {
      clear(listBox).append(h("p", { class: "muted" }, "Only an admin manages invitations."));
      return;
    }
    let invitations;
    try {
      invitations = await api.get("/api/invitations?all=true");
    } catch (error) {
      fail("Invitations", error);
      return;
    }
    if (unmounted) return;
    const rows = invitations.map((invitation) => h("tr", { dataset: { state: invitation.state } },
      h("td", { class: "text" }, invitation.label),
      h("td", { class: "text" }, invitation.run_id === null ? "any" : `run ${invitation.run_id}`),
      h("td", { class: "text" }, when(invitation.expires_at)),
      h("td", { class: "text invite-state" }, invitation.state),
      h("td", { class: "num" }, String(invitation.uses)),
      h("td", { class: "text" }, when(invitation.last_used_at)),
      h("td", null, invitation.state === "active"
        ? h("button", { type: "button", class: "invite-revoke", dataset: { needs: "admin" },
          "aria-label": `Revoke the invitation for ${invitation.label}`, onclick: () => revoke(invitation) }, "Revoke")
        : null)));
    clear(listBox).append(invitations.length
      ? h("table", { class: "steps", id: "invite-table" },
        h("thead", null, h("tr", null, ...["for", "run", "expires", "state", "uses", "last used", ""].map((t) =>
          h("th", { scope: "col", class: "text" }, t)))),
        h("tbody", null, ...rows))
      : h("p", { class: "muted" }, "No invitations yet."));
  }

  load();
  return { unmount() { unmounted = true; } };
}
