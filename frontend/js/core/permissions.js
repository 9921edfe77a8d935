// Controls marked data-needs="control" | "operator" | "admin" are disabled while the
// session does not allow them (a viewer, an operator not holding control), and enabled
// again when it does. Only what this module disabled is re-enabled: a page's own
// reasons for disabling a control stay.

const SELECTOR = "[data-needs]";
const MARK = "needsDisabled";        // dataset flag: disabled here
// The reason this module appended to a title, with or without text before it (a control
// with no title of its own gets the bare reason, which must come off again, not double).
const REASON = /\s*\(needs [^()]*\)$/;

function apply(el, session) {
  const allowed = session.allows(el.dataset.needs);
  if (!allowed && !el.disabled) {
    el.disabled = true;
    el.dataset[MARK] = "";
  } else if (allowed && MARK in el.dataset) {
    el.disabled = false;
    delete el.dataset[MARK];
  }
  const own = el.title.replace(REASON, "");
  el.title = allowed ? own : withReason(own, el.dataset.needs);
}

function withReason(title, needs) {
  const reason = needs === "control" ? "needs control: claim it in the status bar" : `needs the ${needs} role`;
  return `${title} (${reason})`.trim();
}

function applyAll(root, session) {
  if (root.matches?.(SELECTOR)) apply(root, session);
  root.querySelectorAll?.(SELECTOR).forEach((el) => apply(el, session));
}

/**
 * Keep every data-needs control under `root` in step with `session`, including
 * controls pages add later.
 * @param {HTMLElement} root
 * @param {object} session the core session
 */
export function watchPermissions(root, session) {
  new MutationObserver((mutations) => {
    for (const mutation of mutations) {
      if (mutation.type === "attributes") apply(mutation.target, session);
      else mutation.addedNodes.forEach((node) => node.nodeType === 1 && applyAll(node, session));
    }
  }).observe(root, { childList: true, subtree: true, attributes: true, attributeFilter: ["data-needs"] });
  session.onChange(() => applyAll(root, session));
  applyAll(root, session);
}
