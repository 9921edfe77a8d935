// Small DOM helpers: h(tag, attrs, ...children) builds an element, clear(el) empties one.

/**
 * Create an element.
 * @param {string} tag  element name, e.g. "button"
 * @param {object|null} attrs  attributes; `class`, `dataset` (object), `style` (object),
 *   `on<event>` (listener functions), boolean values set or omit the attribute,
 *   `value`/`checked`/`disabled` are set as properties
 * @param {...(Node|string|number|null|false|Array)} children  nested arrays are flattened,
 *   null/false/undefined skipped, strings and numbers become text
 * @returns {HTMLElement}
 */
export function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") el.className = value;
    else if (key === "dataset") Object.assign(el.dataset, value);
    else if (key === "style" && typeof value === "object") Object.assign(el.style, value);
    else if (key.startsWith("on") && typeof value === "function") el.addEventListener(key.slice(2), value);
    else if (key === "value" || key === "checked" || key === "disabled" || key === "selected") el[key] = value;
    else el.setAttribute(key, value === true ? "" : String(value));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children) {
    if (child === null || child === undefined || child === false) continue;
    if (Array.isArray(child)) append(el, child);
    else el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

/** Remove every child of `el`; returns `el`. */
export function clear(el) {
  while (el.firstChild) el.removeChild(el.firstChild);
  return el;
}
