// Handing control over, the page's half (backend/services/control_handover.py has the rules):
// the admin's reason for a takeover, asked in a modal dialog like core/confirm.js's, and the
// line in the status bar that shows a request to its holder ("B asks for control — Accept /
// Decline, 25 s left"), to its requester ("waiting for A to answer (25 s)"), and to everyone
// who left the box holding.

import { h, clear } from "./dom.js";

export const MAX_REASON_LENGTH = 200;       // backend/services/control.py MAX_REASON_LENGTH

/**
 * Ask for the reason of a takeover.
 * @param {object} what
 * @param {string} what.title   e.g. "Take control over from operator1?"
 * @param {string[]} [what.details]  what will happen, one line each
 * @param {string} [what.confirm]    the confirm button's label
 * @returns {Promise<string|null>} the reason (trimmed, 1-200 characters), null when cancelled
 */
export function askReason({ title, details = [], confirm = "Take over" }) {
  const input = h("textarea", { id: "handover-reason", class: "handover-reason", rows: 2,
    maxlength: MAX_REASON_LENGTH, required: true, placeholder: "Why (told to the holder, kept in the event log)",
    style: { display: "block", width: "100%", boxSizing: "border-box", margin: "4px 0 12px" } });
  const cancelButton = h("button", { type: "button", class: "confirm-cancel" }, "Cancel");
  const okButton = h("button", { type: "button", class: "confirm-ok danger", disabled: true }, confirm);
  const dialog = h("dialog", { class: "confirm", "aria-labelledby": "handover-title" },
    h("h2", { id: "handover-title" }, title),
    details.length ? h("ul", { class: "confirm-details" }, details.map((line) => h("li", null, line))) : null,
    h("label", { for: "handover-reason" }, "Reason"), input,
    h("div", { class: "confirm-buttons" }, cancelButton, okButton));
  input.addEventListener("input", () => { okButton.disabled = input.value.trim() === ""; });
  document.body.append(dialog);
  return new Promise((resolve) => {
    const done = (value) => {
      dialog.close();
      dialog.remove();
      resolve(value);
    };
    cancelButton.addEventListener("click", () => done(null));
    okButton.addEventListener("click", () => done(input.value.trim()));
    dialog.addEventListener("cancel", (event) => { event.preventDefault(); done(null); });
    dialog.showModal();
    input.focus();
  });
}

const SESSION_ENDED = "control-session-ended";

/**
 * The status bar's handover line.
 * @param {object} actions {accept(), decline(), withdraw()} (each returns a promise)
 * @returns {{element: HTMLElement, show(state, me, receivedAt): void, tick(): void}}
 */
export function handoverLine(actions) {
  const element = h("span", { id: "sb-handover", class: "sb-handover", hidden: true });
  let shown = null;        // {text(secondsLeft), deadline (performance.now() ms), buttons}

  function render() {
    if (shown === null) {
      element.hidden = true;
      clear(element);
      return;
    }
    const left = shown.deadline === null ? null : Math.max(0, Math.ceil((shown.deadline - performance.now()) / 1000));
    const text = element.querySelector(".sb-handover-text");
    if (text && element.dataset.kind === shown.kind) {
      text.textContent = shown.text(left);
      return;
    }
    element.dataset.kind = shown.kind;
    clear(element).append(h("span", { class: "sb-handover-text" }, shown.text(left)), ...shown.buttons());
    element.hidden = false;
  }

  const button = (id, label, onclick, cls = "small") =>
    h("button", { id, type: "button", class: cls, dataset: { needs: "operator" }, onclick }, label);

  return {
    element,
    /** From a GET /api/control answer `state` for user `me`, read at `receivedAt` (performance.now()). */
    show(state, me, receivedAt) {
      const request = state.request;
      const deadline = request ? receivedAt + request.seconds_left * 1000 : null;
      const left = state.notices.filter((n) => n.kind === SESSION_ENDED).at(-1);
      if (request && request.to === me) {
        shown = { kind: "asked", deadline,
          text: (s) => `${request.by} asks for control (${s} s left)`,
          buttons: () => [button("sb-accept", "Accept", actions.accept, "small primary"),
            button("sb-decline", "Decline", actions.decline)] };
      } else if (request && request.by === me) {
        shown = { kind: "waiting", deadline,
          text: (s) => `waiting for ${request.to} to answer (${s} s)`,
          buttons: () => [button("sb-withdraw", "Withdraw", actions.withdraw)] };
      } else if (state.holder === null && left) {
        shown = { kind: "left", deadline: null, text: () => left.message, buttons: () => [] };
      } else {
        shown = null;
      }
      render();
    },
    /** Count the time left down between polls. */
    tick: render,
  };
}
