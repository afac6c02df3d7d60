/* Form fields built from a JSON Schema node (the job schema embedded in the page): the widget, its default,
   range, enum and description all come from the schema. A field knows its dotted job path; get() returns the
   value to send (undefined: leave it to the default), set(v) shows a value, showError(text) marks it. */
"use strict";

const SchemaForm = (() => {
  const { el } = HL;

  class ClientError extends Error {}

  function makeResolver(root) {
    const deref = (node) => {
      let n = node;
      for (let i = 0; n && n.$ref && i < 32; i++) {
        const parts = n.$ref.replace(/^#\//, "").split("/");
        let t = root;
        for (const p of parts) t = t[p];
        n = Object.assign({}, t, Object.fromEntries(Object.entries(n).filter(([k]) => k !== "$ref")));
      }
      return n;
    };
    /* the one object (or array) of an optional node: {"anyOf": [{"$ref": ...}, {"type": "null"}]} */
    const solid = (node) => {
      if (!node || !node.anyOf || node.properties || node.items) return node;
      const alts = node.anyOf.map(deref).filter((a) => a.type !== "null");
      return alts.length === 1 ? Object.assign({}, alts[0], node.description ? { description: node.description } : {}) : node;
    };
    /* the schema node at a dotted path ("scene.grooms.0.material.melanin"); null when there is none. A union of
       objects (the lights, {"oneOf": [...]}) is not stepped into: members() lists its alternatives. */
    const at = (path) => {
      let node = deref(root);
      for (const part of path.split(".")) {
        node = solid(node);
        if (!node) return null;
        if (/^\d+$/.test(part)) {
          node = deref(node.items || (node.prefixItems && node.prefixItems[+part]));
        } else {
          node = node.properties ? deref(node.properties[part]) : null;
        }
      }
      return node;
    };
    /* the alternatives of a union node ({"oneOf": [...]}), dereferenced; [] for anything else */
    const members = (node) => (node && node.oneOf ? node.oneOf.map(deref) : []);
    return { deref, at, solid, members };
  }

  /* What kind of input a schema node needs, with its range and default. */
  function describe(node, deref) {
    let n = deref(node);
    let nullable = false;
    let alternatives = null;
    if (Array.isArray(n.type)) {   // {"type": ["integer", "null"]}
      nullable = n.type.includes("null");
      const rest = n.type.filter((t) => t !== "null");
      n = Object.assign({}, n, { type: rest.length === 1 ? rest[0] : rest });
    }
    if (n.anyOf) {
      const alts = n.anyOf.map(deref);
      nullable = alts.some((a) => a.type === "null");
      const rest = alts.filter((a) => a.type !== "null");
      if (rest.length === 1) n = Object.assign({}, n, rest[0]);
      else alternatives = rest;
    }
    const info = {
      title: node.title || n.title || "", description: node.description || n.description || "",
      default: node.default !== undefined ? node.default : n.default, nullable,
      min: n.minimum, max: n.maximum, exclMin: n.exclusiveMinimum, exclMax: n.exclusiveMaximum,
    };
    if (alternatives) {
      const num = alternatives.find((a) => a.type === "number" || a.type === "integer");
      const arr = alternatives.find((a) => a.type === "array");
      if (num && arr) {
        Object.assign(info, { kind: "numOrVec", min: num.minimum, max: num.maximum, len: arr.minItems || 3 });
        return info;
      }
      info.kind = "unsupported";
      return info;
    }
    if (n.enum) Object.assign(info, { kind: "enum", options: n.enum });
    else if (n.const !== undefined) Object.assign(info, { kind: "unsupported" });
    else if (n.type === "boolean") info.kind = "bool";
    else if (n.type === "integer") info.kind = "int";
    else if (n.type === "number") info.kind = "number";
    else if (n.type === "string") Object.assign(info, { kind: "string", maxLength: n.maxLength });
    else if (n.type === "array" && n.prefixItems && n.prefixItems.every((p) => ["number", "integer"].includes(deref(p).type))) {
      const comp = deref(n.prefixItems[0]);
      Object.assign(info, { kind: "vec", len: n.prefixItems.length, min: comp.minimum, max: comp.maximum,
                            exclMin: comp.exclusiveMinimum, exclMax: comp.exclusiveMaximum });
    } else if (n.type === "array" && n.items && deref(n.items).enum) {
      const opts = deref(n.items).enum;
      Object.assign(info, { kind: "enumList", options: opts });
      if (info.default === undefined) info.default = opts.slice();
    } else info.kind = "unsupported";
    return info;
  }

  function rangeText(info) {
    const lo = info.min !== undefined ? "[" + info.min : info.exclMin !== undefined ? "(" + info.exclMin : null;
    const hi = info.max !== undefined ? info.max + "]" : info.exclMax !== undefined ? info.exclMax + ")" : null;
    if (lo === null && hi === null) return "";
    return (lo || "(-∞") + ", " + (hi || "∞)");
  }

  function parseNumber(text, info, label) {
    const t = text.trim();
    if (t === "") return undefined;
    if (info.nullable && /^(none|null)$/i.test(t)) return null;
    const v = Number(t);
    if (!Number.isFinite(v)) throw new ClientError(`${label}: ${JSON.stringify(t)} is not a number`);
    return v;
  }

  const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);
  const hex2 = (v) => Math.round(Math.min(1, Math.max(0, v)) * 255).toString(16).padStart(2, "0");

  /* One field. path: the dotted path errors name (and the document key); opts: {label, node, deref, aliases} */
  function makeField(path, node, deref, opts) {
    opts = opts || {};
    const info = describe(node, deref);
    if (info.kind === "unsupported") return null;
    const key = path.split(".").pop();
    const id = "f-" + path.replace(/[^A-Za-z0-9_]/g, "-");
    const label = opts.label || info.title || key;
    const range = rangeText(info);
    const control = el("div", { class: "control" });
    const errorBox = el("div", { class: "error-text", dataset: { errorFor: path } });
    const wrap = el("div", { class: "field kind-" + info.kind, dataset: { path } },
      el("label", { for: id, title: path }, label, range ? el("span", { class: "range", text: " " + range }) : null),
      control, errorBox,
      info.description ? el("p", { class: "help", title: info.description, text: info.description }) : null);
    let get, set;
    const defaultText = (v) => v === null || v === undefined ? (info.nullable ? "none" : "") : String(v);

    if (info.kind === "enum") {
      const sel = el("select", { id, name: path }, info.options.map((o) => el("option", { value: o, text: String(o) })));
      control.append(sel);
      get = () => sel.value;
      set = (v) => { sel.value = v === undefined || v === null ? info.default : v; };
    } else if (info.kind === "bool") {
      const cb = el("input", { id, name: path, type: "checkbox" });
      control.append(cb);
      get = () => cb.checked;
      set = (v) => { cb.checked = v === undefined ? !!info.default : !!v; };
    } else if (info.kind === "int" || info.kind === "number") {
      const input = el("input", { id, name: path, type: "text", inputmode: info.kind === "int" ? "numeric" : "decimal",
                                  placeholder: defaultText(info.default) || (info.nullable ? "none" : ""), spellcheck: "false" });
      control.append(input);
      const lo = info.min !== undefined ? info.min : info.exclMin;
      const hi = info.max !== undefined ? info.max : info.exclMax;
      if (info.kind === "number" && lo !== undefined && hi !== undefined && hi - lo <= 20) {
        const slider = el("input", { type: "range", min: lo, max: hi, step: (hi - lo) / 200, tabindex: "-1",
                                     "aria-label": label + " slider" });
        slider.addEventListener("input", () => { input.value = String(+(+slider.value).toFixed(4)); input.dispatchEvent(new Event("input", { bubbles: true })); });
        input.addEventListener("input", () => { const v = Number(input.value); if (input.value.trim() !== "" && Number.isFinite(v)) slider.value = v; });
        control.prepend(slider);
        wrap._slider = slider;
      }
      get = () => parseNumber(input.value, info, path);
      set = (v) => {
        input.value = v === undefined || same(v, info.default) ? "" : (v === null ? "none" : String(v));
        input.dispatchEvent(new Event("input"));
        if (wrap._slider && (v === undefined || v === null)) wrap._slider.value = info.default === null || info.default === undefined ? lo : info.default;
      };
    } else if (info.kind === "vec") {
      const comps = [];
      const names = info.len === 3 && info.max === 1 && info.min === 0 ? ["R", "G", "B"] : ["X", "Y", "Z", "W"];
      for (let i = 0; i < info.len; i++) {
        const input = el("input", { id: i === 0 ? id : id + "-" + i, type: "text", inputmode: "decimal", class: "comp",
                                    "aria-label": label + " " + names[i], dataset: { comp: i },
                                    placeholder: info.default ? String(info.default[i]) : "" });
        comps.push(input);
        control.append(input);
      }
      let swatch = null;
      if (names[0] === "R") {
        swatch = el("input", { type: "color", "aria-label": label + " colour" });
        control.append(swatch);
        const sync = () => {
          const v = comps.map((c, i) => c.value.trim() === "" ? (info.default ? info.default[i] : 0) : Number(c.value));
          if (v.every(Number.isFinite)) swatch.value = "#" + v.map(hex2).join("");
        };
        comps.forEach((c) => c.addEventListener("input", sync));
        swatch.addEventListener("input", () => {
          const h = swatch.value;
          [1, 3, 5].forEach((o, i) => { comps[i].value = String(+(parseInt(h.slice(o, o + 2), 16) / 255).toFixed(3)); });
        });
        wrap._sync = sync;
      }
      get = () => {
        if (comps.every((c) => c.value.trim() === "")) return undefined;
        return comps.map((c, i) => {
          const t = c.value.trim();
          if (t === "") return info.default ? info.default[i] : 0;
          const v = Number(t);
          if (!Number.isFinite(v)) throw new ClientError(`${path}.${i}: ${JSON.stringify(t)} is not a number`);
          return v;
        });
      };
      set = (v) => {
        const show = v !== undefined && v !== null && !same(v, info.default);
        comps.forEach((c, i) => { c.value = show ? String(v[i]) : ""; });
        if (wrap._sync) wrap._sync();
      };
    } else if (info.kind === "numOrVec") {
      const input = el("input", { id, name: path, type: "text", inputmode: "decimal", spellcheck: "false",
                                  placeholder: (info.default === null || info.default === undefined ? "none" : String(info.default)) + "  (or R, G, B)" });
      control.append(input);
      get = () => {
        const t = input.value.trim();
        if (t === "") return undefined;
        const parts = t.replace(/^\[|\]$/g, "").split(/[\s,]+/).filter(Boolean);
        const nums = parts.map(Number);
        if (!nums.every(Number.isFinite)) throw new ClientError(`${path}: ${JSON.stringify(t)} is not a number or R, G, B`);
        return nums.length === 1 ? nums[0] : nums;
      };
      set = (v) => { input.value = v === undefined || same(v, info.default) ? "" : (Array.isArray(v) ? v.join(", ") : String(v)); };
    } else if (info.kind === "enumList") {
      const boxes = info.options.map((o) => {
        const cb = el("input", { type: "checkbox", value: o, id: id + "-" + o.replace(/\W/g, "-") });
        control.append(el("label", { class: "check" }, cb, " " + o));
        return cb;
      });
      get = () => boxes.filter((b) => b.checked).map((b) => b.value);
      set = (v) => { const on = v === undefined || v === null ? info.default : v; boxes.forEach((b) => { b.checked = on.includes(b.value); }); };
    } else if (info.kind === "string") {
      const input = el("input", { id, name: path, type: "text", spellcheck: "false", placeholder: defaultText(info.default) });
      control.append(input);
      get = () => input.value.trim() === "" ? undefined : input.value.trim();
      set = (v) => { input.value = v === undefined || v === null || same(v, info.default) ? "" : String(v); };
    }
    set(undefined);
    const field = {
      path, info, el: wrap, label, aliases: opts.aliases || [],
      get, set,
      reset() { set(undefined); },
      /* the value to put in the document, or undefined when it is the schema default */
      value() { const v = get(); return v === undefined || same(v, info.default) ? undefined : v; },
      showError(text) {
        wrap.classList.add("has-error");
        errorBox.textContent = errorBox.textContent ? errorBox.textContent + "\n" + text : text;
      },
      clearError() { wrap.classList.remove("has-error"); errorBox.textContent = ""; },
      focus() { const f = wrap.querySelector("input:not([type=range]),select"); if (f) f.focus(); },
    };
    wrap._field = field;
    return field;
  }

  return { makeResolver, describe, makeField, rangeText, ClientError, same };
})();
