// Toasts: short messages in the corner, errors kept longer, each closable. One toast per
// event: a toast whose key matches one still shown replaces it instead of stacking (its
// timer starts again), and the same message again is counted on it ("×2"). The key is the
// caller's, or by default the message's subject, the text before its first colon with case
// and punctuation ignored: the shell's "E-STOP: hydraulics off" and the status bar's
// "e-stop: emergency stop" for the same press are one toast.

import { h } from "./dom.js";

const SHOWN_MS = { info: 4000, error: 10000 };
const MAX_SHOWN = 5;

/** The default key of `message`: its subject (before the first ":"), letters and digits only. */
export function toastKey(message) {
  const subject = String(message).split(":")[0];
  return subject.toLowerCase().replace(/[^a-z0-9]/g, "");
}

/**
 * Show `message` as a toast, or update the shown toast of the same event.
 * @param {string} message
 * @param {"info"|"error"} [kind]
 * @param {{key?: string}} [options] `key`: toasts of one event share it (default: toastKey(message))
 * @returns {HTMLElement|undefined} the toast element
 */
export function toast(message, kind = "info", { key } = {}) {
  const box = document.getElementById("toasts");
  if (!box) return undefined;
  const id = `${kind}:${key ?? toastKey(message)}`;
  const shown = [...box.children].find((item) => item.dataset.key === id);
  if (shown) {
    shown.update(message);
    return shown;
  }
  const text = h("span", { class: "toast-text" }, message);
  const count = h("span", { class: "toast-count", hidden: true });
  const close = h("button", { type: "button", class: "toast-close", "aria-label": "Dismiss" }, "×");
  const item = h("div", { class: `toast toast-${kind}`, role: kind === "error" ? "alert" : "status",
    dataset: { key: id, count: "1" } }, text, count, close);
  let timer = 0;
  const remove = () => { clearTimeout(timer); item.remove(); };
  const keep = () => {
    clearTimeout(timer);
    timer = setTimeout(remove, SHOWN_MS[kind] ?? SHOWN_MS.info);
  };
  item.update = (next) => {
    if (next === text.textContent) {
      const n = Number(item.dataset.count) + 1;
      item.dataset.count = String(n);
      count.textContent = `×${n}`;
      count.hidden = false;
    } else {
      text.textContent = next;
    }
    keep();
  };
  close.addEventListener("click", remove);
  box.append(item);
  while (box.children.length > MAX_SHOWN) box.firstElementChild.remove();
  keep();
  return item;
}
