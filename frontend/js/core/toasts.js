// Toasts: short messages in the corner, errors kept longer, each closable.

import { h } from "./dom.js";

const SHOWN_MS = { info: 4000, error: 10000 };
const MAX_SHOWN = 5;

/**
 * Show `message` as a toast.
 * @param {string} message
 * @param {"info"|"error"} [kind]
 */
export function toast(message, kind = "info") {
  const box = document.getElementById("toasts");
  if (!box) return;
  const close = h("button", { type: "button", class: "toast-close", "aria-label": "Dismiss" }, "×");
  const item = h("div", { class: `toast toast-${kind}`, role: kind === "error" ? "alert" : "status" },
    h("span", { class: "toast-text" }, message), close);
  const remove = () => item.remove();
  close.addEventListener("click", remove);
  box.append(item);
  while (box.children.length > MAX_SHOWN) box.firstElementChild.remove();
  setTimeout(remove, SHOWN_MS[kind] ?? SHOWN_MS.info);
}
