/* The lookdev page: one job, a wedge or a turntable from a form built from the job schema; the job list. */
"use strict";

(() => {
  const { api, el, toast, fmt, FINAL } = HL;
  const readJSON = (id) => JSON.parse(document.getElementById(id).textContent);
  const schema = readJSON("job-schema");
  const groomSources = readJSON("groom-sources");
  const turntableSchema = readJSON("turntable-schema");
  const limits = readJSON("service-limits");
  const R = SchemaForm.makeResolver(schema);
  const $ = (id) => document.getElementById(id);
  const form = $("job-form");
  const FIELDS = new Map();          // path -> field (job fields, pseudo fields for groom params, wedge, options)
  const JOB_FIELDS = [];             // fields whose path is a job document path

  const G = "scene.grooms.0";
  const M = "scene.meshes.0";

  function register(field, container, isJob) {
    if (!field) return null;
    FIELDS.set(field.path, field);
    for (const a of field.aliases) FIELDS.set(a, field);
    if (isJob) JOB_FIELDS.push(field);
    container.append(field.el);
    return field;
  }

  function jobField(path, container, opts) {
    const node = R.at(path);
    if (!node) return null;
    return register(SchemaForm.makeField(path, node, R.deref, opts), container, true);
  }

  /* every property of the object at `base` not in `skip`, in schema order */
  function remaining(base, skip) {
    const node = R.at(base);
    return Object.keys((node && node.properties) || {}).filter((k) => !skip.includes(k));
  }

  // ---------------------------------------------------------------------------------------------- groom
  const BUILTIN_PARAMS = {};
  for (const [key, spec] of Object.entries(groomSources.params)) {
    const node = Object.assign({ title: key.replace(/_/g, " ") }, spec,
      { description: `builtin groom parameter '${key}' (in the source string)` });
    const f = SchemaForm.makeField("groom." + key, node, (n) => n, { label: key.replace(/_/g, " ") });
    register(f, $("groom-builtin"), false);
    BUILTIN_PARAMS[key] = f;
  }
  const groomKind = $("groom-kind");
  const groomHelp = $("groom-source-help");
  groomHelp.textContent = (R.at(G + ".source") || {}).description || "";

  function showGroomKind() {
    const k = groomKind.value;
    $("groom-builtin").hidden = !k.startsWith("builtin:");
    $("groom-asset").hidden = k !== "asset";
    $("groom-custom").hidden = k !== "custom";
  }
  groomKind.addEventListener("change", showGroomKind);

  function groomSource() {
    const k = groomKind.value;
    if (k.startsWith("builtin:")) {
      const q = [];
      for (const [key, f] of Object.entries(BUILTIN_PARAMS)) {
        const v = f.value();
        if (v !== undefined && v !== null) q.push(`${key}=${v}`);
      }
      return k + (q.length ? "?" + q.join("&") : "");
    }
    if (k === "asset") {
      const id = $("groom-asset-select").value;
      if (!id) throw new SchemaForm.ClientError(`${G}.source: pick an uploaded groom or upload one`);
      const q = $("groom-asset-query").value.trim().replace(/^\?/, "");
      return "asset:" + id + (q ? "?" + q : "");
    }
    const s = $("groom-custom-source").value.trim();
    if (!s) throw new SchemaForm.ClientError(`${G}.source: enter a source string`);
    return s;
  }

  const ASSET_FILE = /^file:.*\/assets\/([0-9a-f]{64})\.[A-Za-z]+(?:\?(.*))?$/;

  function setGroomSource(src) {
    Object.values(BUILTIN_PARAMS).forEach((f) => f.reset());
    $("groom-asset-query").value = "";
    const m = /^(builtin:[a-z]+)(?:\?(.*))?$/.exec(src || "");
    const a = ASSET_FILE.exec(src || "") || /^asset:([0-9a-f]{64})(?:\?(.*))?$/.exec(src || "");
    if (!src) {
      groomKind.value = "builtin:" + groomSources.names[0];
    } else if (m && [...groomKind.options].some((o) => o.value === m[1])) {
      groomKind.value = m[1];
      for (const item of (m[2] || "").split("&").filter(Boolean)) {
        const [k, v] = item.split("=");
        if (BUILTIN_PARAMS[k]) BUILTIN_PARAMS[k].set(Number(v));
      }
    } else if (a) {
      groomKind.value = "asset";
      ensureAssetOption($("groom-asset-select"), a[1], a[1].slice(0, 12));
      $("groom-asset-select").value = a[1];
      $("groom-asset-query").value = a[2] || "";
    } else {
      groomKind.value = "custom";
      $("groom-custom-source").value = src;
    }
    showGroomKind();
  }

  const transformBox = el("div", { class: "grid" });
  $("groom-fields").append(el("details", {}, el("summary", { text: "Groom transform" }), transformBox));
  jobField(G + ".transform.scale", transformBox);
  jobField(G + ".transform.translate", transformBox);

  // ---------------------------------------------------------------------------------------------- mesh
  const meshKind = $("mesh-kind");
  function showMeshKind() {
    $("mesh-asset").hidden = meshKind.value !== "asset";
    $("mesh-fields").hidden = meshKind.value === "none";
  }
  meshKind.addEventListener("change", showMeshKind);
  for (const k of ["radius", "center", "albedo"]) jobField(`${M}.${k}`, $("mesh-fields"));

  function meshSource() {
    if (meshKind.value === "none") return null;
    if (meshKind.value === "asset") {
      const id = $("mesh-asset-select").value;
      if (!id) throw new SchemaForm.ClientError(`${M}.source: pick an uploaded mesh or upload one`);
      return "asset:" + id;
    }
    return meshKind.value;
  }

  // ---------------------------------------------------------------------------------------------- material
  const MAT = G + ".material";
  const MATERIAL_MAIN = ["model", "melanin", "melanin_redness", "longitudinal_roughness", "azimuthal_roughness",
                         "cuticle_tilt_deg", "ior"];
  const LOOKDEV = ["melanin_randomize", "roughness_randomize", "tip_melanin", "tint", "coat"];
  MATERIAL_MAIN.forEach((k) => jobField(`${MAT}.${k}`, $("material-fields")));
  LOOKDEV.forEach((k) => jobField(`${MAT}.${k}`, $("lookdev-fields")));
  remaining(MAT, [...MATERIAL_MAIN, ...LOOKDEV]).forEach((k) => jobField(`${MAT}.${k}`, $("material-more")));

  // ---------------------------------------------------------------------------------------------- render
  /* The quality is set one of three ways (the "Quality" radio group): the settings themselves (spp, bounces,
     adaptive sampling: QUALITY_PATHS), a time budget (?time_budget_ms=: the service picks the knobs) or a quality
     target (?target_error=: render until the estimated rel-MSE is reached, render.spp the cap). Only the chosen
     way's fields are submitted; the others keep what was typed in them. */
  const RENDER_MAIN = ["width", "height", "denoise"];
  const QUALITY_MAIN = ["spp", "max_bounces", "max_opaque_bounces"];
  const QUALITY_PATHS = new Set(QUALITY_MAIN.map((k) => "render." + k));
  RENDER_MAIN.forEach((k) => jobField("render." + k, $("render-fields")));
  QUALITY_MAIN.forEach((k) => jobField("render." + k, $("quality-settings-fields")));
  remaining("render", [...RENDER_MAIN, ...QUALITY_MAIN, "adaptive", "target_error"])
    .forEach((k) => jobField("render." + k, $("render-more")));

  // adaptive sampling (render.adaptive: null, or {noise_threshold, min_spp}): a switch and the object's fields
  const ADAPTIVE = R.solid(R.at("render.adaptive")) || {};
  const adaptiveOn = register(SchemaForm.makeField("render.adaptive",
    { type: "boolean", default: false, title: "Adaptive sampling", description: ADAPTIVE.description || "" }, (n) => n),
    $("adaptive-fields"), false);
  const ADAPTIVE_FIELDS = {};
  for (const k of Object.keys(ADAPTIVE.properties || {})) {
    const f = register(SchemaForm.makeField("render.adaptive." + k, R.at("render.adaptive." + k), R.deref,
      { label: k.replace(/_/g, " ") }), $("adaptive-fields"), false);
    if (f) ADAPTIVE_FIELDS[k] = f;
  }
  const showAdaptive = () => { Object.values(ADAPTIVE_FIELDS).forEach((f) => { f.el.hidden = !adaptiveOn.get(); }); };
  adaptiveOn.el.querySelector("input").addEventListener("change", showAdaptive);
  function adaptiveDocument() {
    if (!adaptiveOn.get()) return undefined;
    const out = {};
    for (const [k, f] of Object.entries(ADAPTIVE_FIELDS)) { const v = f.get(); out[k] = v === undefined ? f.info.default : v; }
    return out;
  }
  function setAdaptive(a) {
    adaptiveOn.set(!!(a && typeof a === "object"));
    for (const [k, f] of Object.entries(ADAPTIVE_FIELDS)) f.set(a && typeof a === "object" ? a[k] : undefined);
    showAdaptive();
  }

  // ---------------------------------------------------------------------------------------------- geometry, LOD
  jobField("geometry.mode", $("geometry-fields"));
  remaining("geometry", ["mode"]).forEach((k) => jobField("geometry." + k, $("geometry-more")));
  const LOD_MAIN = ["strand_fraction", "max_strands", "segment_budget", "thickness_compensation"];
  LOD_MAIN.forEach((k) => jobField("lod." + k, $("lod-fields")));
  remaining("lod", LOD_MAIN).forEach((k) => jobField("lod." + k, $("lod-more")));

  // ---------------------------------------------------------------------------------------------- camera, env
  remaining("scene.camera", []).forEach((k) => jobField("scene.camera." + k, $("camera-fields"), { label: "camera " + k.replace(/_/g, " ") }));
  remaining("scene.environment", []).forEach((k) => jobField("scene.environment." + k, $("environment-fields"), { label: "environment " + k.replace(/_/g, " ") }));

  // ---------------------------------------------------------------------------------------------- lighting
  /* The lights: one card per light of the job's own, its fields those of its type in the schema's light union
     (scene.lights items: {"oneOf": [directional, sphere, rect]}); the rig: scene.rig's fields, "none" = no rig.
     The lights a job renders (its own, then the rig's) come from the service (POST /ui/lights, the schema's own
     expansion) and are listed under the cards; a job with a rig is submitted with that list. */
  const LIGHT_TYPES = {};
  for (const m of R.members(R.deref(R.at("scene.lights").items))) {
    const t = R.deref(m.properties.type);
    LIGHT_TYPES[t.const !== undefined ? t.const : t.default] = m;
  }
  const MAX_LIGHTS = R.at("scene.lights").maxItems || 16;
  const LIGHT_SKIP = ["type", "rig"];
  const lightCards = [];            // {type, fields: [field], el}
  const LIGHT_PATHS = new Set();    // the card fields' paths in FIELDS

  function lightCard(i, type, values) {
    const member = LIGHT_TYPES[type];
    const base = `scene.lights.${i}`;
    const typeSel = el("select", { id: `light-${i}-type`, "aria-label": `light ${i + 1} type` },
      Object.keys(LIGHT_TYPES).map((t) => el("option", { value: t, text: t })));
    typeSel.value = type;
    const remove = el("button", { type: "button", class: "remove-light", id: `light-${i}-remove`, text: "Remove" });
    const grid = el("div", { class: "grid" });
    const err = el("div", { class: "error-text", dataset: { errorFor: base } });
    const card = { type, fields: [], el: el("div", { class: "light-card", dataset: { path: base, type } },
      el("div", { class: "light-head" }, el("b", { text: `Light ${i + 1}` }), typeSel, el("span", { class: "spacer" }), remove), err, grid) };
    for (const [k, node] of Object.entries(member.properties)) {
      if (LIGHT_SKIP.includes(k)) continue;
      const f = SchemaForm.makeField(`${base}.${k}`, node, R.deref, { label: k.replace(/_/g, " ") });
      if (!f) continue;
      f.set(values ? values[k] : undefined);
      grid.append(f.el);
      FIELDS.set(f.path, f);
      LIGHT_PATHS.add(f.path);
      card.fields.push(f);
    }
    const pseudo = {
      path: base, el: card.el,
      showError(t) { card.el.classList.add("has-error"); err.textContent = err.textContent ? err.textContent + "\n" + t : t; },
      clearError() { card.el.classList.remove("has-error"); err.textContent = ""; },
      focus() { typeSel.focus(); },
    };
    FIELDS.set(base, pseudo);
    LIGHT_PATHS.add(base);
    typeSel.addEventListener("change", () => {   // keep what the new type also has (position, power, name ...)
      const docs = lightDocs(true);
      const keep = Object.fromEntries(Object.entries(docs[i]).filter(([k]) => k in LIGHT_TYPES[typeSel.value].properties));
      docs[i] = Object.assign(keep, { type: typeSel.value });
      setLights(docs);
    });
    remove.addEventListener("click", () => { const docs = lightDocs(true); docs.splice(i, 1); setLights(docs); });
    return card;
  }

  /* the cards' light documents: the type and what differs from the schema's defaults (lenient: unparsable
     values are left out, for rebuilding the cards) */
  function lightDocs(lenient) {
    return lightCards.map((c) => {
      const doc = { type: c.type };
      for (const f of c.fields) {
        let v;
        try { v = f.value(); } catch (e) { if (!lenient) throw e; v = undefined; }
        if (v !== undefined) doc[f.path.split(".").pop()] = v;
      }
      return doc;
    });
  }

  function setLights(docs) {
    for (const p of LIGHT_PATHS) FIELDS.delete(p);
    LIGHT_PATHS.clear();
    lightCards.length = 0;
    const list = $("lights-list");
    list.replaceChildren();
    docs.forEach((d, i) => {
      const type = LIGHT_TYPES[d.type || "directional"] ? (d.type || "directional") : "directional";
      const card = lightCard(i, type, d);
      lightCards.push(card);
      list.append(card.el);
    });
    if (!docs.length) list.append(el("p", { class: "muted small", text: "No lights of the job's own." }));
    $("lights-count").textContent = `${docs.length} light(s) of the job's own; at most ${MAX_LIGHTS} with the rig's`;
    $("add-light").disabled = docs.length >= MAX_LIGHTS;
    refreshLights();
  }
  const DEFAULT_LIGHTS = [{ type: "directional" }];
  const isDefaultLights = (docs) => SchemaForm.same(docs, DEFAULT_LIGHTS);

  $("add-light-type").append(...Object.keys(LIGHT_TYPES).map((t) => el("option", { value: t, text: t })));
  $("add-light-type").value = LIGHT_TYPES.rect ? "rect" : Object.keys(LIGHT_TYPES)[0];
  $("add-light").addEventListener("click", () => setLights([...lightDocs(true), { type: $("add-light-type").value }]));

  // the rig: a preset select (none = no scene.rig) and the rest of scene.rig's fields
  const RIG = R.solid(R.at("scene.rig"));
  const rigPreset = el("select", { id: "rig-preset", name: "scene.rig.preset" },
    el("option", { value: "", text: "none" }), R.deref(RIG.properties.preset).enum.map((p) => el("option", { value: p, text: p })));
  const rigErr = el("div", { class: "error-text", dataset: { errorFor: "scene.rig" } });
  const rigWrap = el("div", { class: "field", dataset: { path: "scene.rig" } },
    el("label", { for: "rig-preset", text: "Lookdev rig" }), el("div", { class: "control" }, rigPreset), rigErr,
    el("p", { class: "help", text: R.deref(RIG.properties.preset).description || RIG.description || "" }));
  $("rig-fields").append(rigWrap);
  const rigPseudo = {
    path: "scene.rig", aliases: ["scene.rig.preset"], el: rigWrap,
    showError(t) { rigWrap.classList.add("has-error"); rigErr.textContent = rigErr.textContent ? rigErr.textContent + "\n" + t : t; },
    clearError() { rigWrap.classList.remove("has-error"); rigErr.textContent = ""; },
    focus() { rigPreset.focus(); },
  };
  FIELDS.set("scene.rig", rigPseudo);
  FIELDS.set("scene.rig.preset", rigPseudo);
  const RIG_FIELDS = [];
  for (const k of Object.keys(RIG.properties)) {
    if (k === "preset") continue;
    const f = register(SchemaForm.makeField("scene.rig." + k, R.at("scene.rig." + k), R.deref, { label: "rig " + k.replace(/_/g, " ") }), $("rig-fields"), false);
    if (f) RIG_FIELDS.push(f);
  }
  const showRig = () => { RIG_FIELDS.forEach((f) => { f.el.hidden = !rigPreset.value; }); };
  rigPreset.addEventListener("change", () => {
    // a rig replaces the default light, as in the schema (scene.lights left out beside scene.rig: none)
    if (rigPreset.value && isDefaultLights(lightDocs(true))) setLights([]);
    showRig();
    refreshLights();
  });

  function rigDocument() {
    if (!rigPreset.value) return undefined;
    const rig = { preset: rigPreset.value };
    for (const f of RIG_FIELDS) { const v = f.value(); if (v !== undefined) rig[f.path.split(".").pop()] = v; }
    return rig;
  }
  function setRig(rig) {
    rigPreset.value = rig && typeof rig === "object" ? (rig.preset || R.deref(RIG.properties.preset).default) : "";
    RIG_FIELDS.forEach((f) => f.set(rig && typeof rig === "object" ? rig[f.path.split(".").pop()] : undefined));
    showRig();
  }

  /* the lighting part of the form's document: scene.lights (left out while it is the one default light) and
     scene.rig */
  function lightingDocument(doc) {
    const own = lightDocs(false);
    const rig = rigDocument();
    if (rig || !isDefaultLights(own)) setPath(doc, "scene.lights", own);
    if (rig) setPath(doc, "scene.rig", rig);
    return doc;
  }

  /* POST /ui/lights with the lighting of `doc`: {lights} or {errors} (no token, nothing stored) */
  async function renderedLights(doc) {
    const scene = doc.scene || {};
    const body = { scene: Object.fromEntries(["camera", "lights", "rig", "environment"].filter((k) => k in scene).map((k) => [k, scene[k]])) };
    let r;
    try {
      r = await fetch("/ui/lights", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
    } catch (e) {
      return { errors: ["the service cannot be reached (" + e.message + ")"] };
    }
    const data = await r.json().catch(() => ({ errors: [`HTTP ${r.status}`] }));
    if (!r.ok || data.errors) return { errors: data.errors && data.errors.length ? data.errors : [data.detail || `HTTP ${r.status}`] };
    return data;
  }

  const vec = (v) => Array.isArray(v) ? "[" + v.map((x) => fmt.num(x)).join(", ") + "]" : fmt.num(v);
  function lightSummary(lt) {
    const amount = lt.type === "directional" ? `${vec(lt.irradiance)} W/m²`
      : lt.power !== null && lt.power !== undefined ? `${vec(lt.power)} W` : `${vec(lt.radiance)} W/(m²·sr)`;
    const where = lt.type === "directional" ? `towards ${vec(lt.direction_to_light)}`
      : lt.type === "sphere" ? `at ${vec(lt.position)}, radius ${fmt.num(lt.radius)}`
      : `at ${vec(lt.position)}, ${fmt.num(lt.size[0])} × ${fmt.num(lt.size[1])}, ` + (lt.direction ? `facing ${vec(lt.direction)}` : `aimed at ${vec(lt.look_at)}`) + (lt.two_sided ? ", two-sided" : "");
    return [lt.name || "", lt.type, lt.rig ? "rig " + lt.rig : "own", amount, where];
  }

  let lightsSeq = 0, lightsTimer = null;
  function refreshLights() {
    clearTimeout(lightsTimer);
    lightsTimer = setTimeout(showRenderedLights, 250);
  }
  async function showRenderedLights() {
    const seq = ++lightsSeq;
    const box = $("lights-summary");
    let doc;
    try { doc = lightingDocument(cameraEnvironmentDocument()); } catch (e) {
      if (!(e instanceof SchemaForm.ClientError)) throw e;
      box.replaceChildren(el("p", { class: "error-text", text: e.message }));
      return;
    }
    const res = await renderedLights(doc);
    if (seq !== lightsSeq) return;
    if (res.errors) { box.replaceChildren(el("ul", { class: "error-text" }, res.errors.map((t) => el("li", { text: t })))); return; }
    box.dataset.count = String(res.lights.length);
    if (!res.lights.length) { box.replaceChildren(el("p", { class: "muted", text: "No lights: only the environment lights the scene." })); return; }
    box.replaceChildren(el("table", { class: "lights", id: "lights-table" },
      el("thead", {}, el("tr", {}, ["#", "name", "type", "from", "power / irradiance", "where"].map((h) => el("th", { text: h })))),
      el("tbody", {}, res.lights.map((lt, i) => el("tr", { dataset: { rig: lt.rig || "" } },
        el("td", { text: String(i) }), ...lightSummary(lt).map((t) => el("td", { text: t })))))));
  }
  function cameraEnvironmentDocument() {
    const doc = {};
    for (const f of JOB_FIELDS) {
      if (!f.path.startsWith("scene.camera.") && !f.path.startsWith("scene.environment.")) continue;
      const v = f.value();
      if (v !== undefined) setPath(doc, f.path, v);
    }
    return doc;
  }
  for (const id of ["sec-lighting", "camera-fields", "environment-fields"]) {
    $(id).addEventListener("input", refreshLights);
    $(id).addEventListener("change", refreshLights);
  }

  // ---------------------------------------------------------------------------------------------- submission options
  const OPTIONS = {
    priority: { type: "integer", default: 0, minimum: -1000000, maximum: 1000000, title: "Priority", description: "higher runs first" },
    tags: { type: "string", title: "Tags", description: "comma-separated tags for the job list filter" },
    time_limit_s: { anyOf: [{ type: "number", exclusiveMinimum: 0 }, { type: "null" }], default: null, title: "Time limit (s)", description: "seconds one attempt may render" },
    max_attempts: { type: "integer", default: 3, minimum: 1, maximum: 100, title: "Max attempts", description: "attempts before the job fails (transient errors are retried)" },
    time_budget_ms: { anyOf: [{ type: "number", exclusiveMinimum: 0 }, { type: "null" }], default: null, title: "Time budget per frame",
                      description: "the service picks LOD, geometry and sample settings from its latest measured trade table to fit this time, and answers with what it chose" },
  };
  const OPT = {};
  for (const [k, node] of Object.entries(OPTIONS)) {
    const f = SchemaForm.makeField("query." + k, node, (n) => n, { aliases: [k] });
    OPT[k] = register(f, k === "time_budget_ms" ? $("quality-budget-fields") : $("submit-fields"), false);
  }
  OPT.time_budget_ms.el.id = "time-budget-field";

  // ---------------------------------------------------------------------------------------------- quality
  const TARGET_SPP_CAP = 1024;   // the API's cap for ?target_error= when the job gives no render.spp
  const budgetUnit = el("select", { id: "time-budget-unit", "aria-label": "Time budget unit" },
    el("option", { value: "ms", text: "ms" }), el("option", { value: "s", text: "s" }));
  OPT.time_budget_ms.el.querySelector(".control").append(budgetUnit);
  OPT.time_budget_ms.el.querySelector("label .range").textContent = " > 0";
  const targetInput = $("target-error"), targetPreset = $("target-preset"), capInput = $("target-spp-cap");
  const fieldBox = (wrap, input, path) => {
    const err = wrap.querySelector(".error-text");
    return {
      path, el: wrap, aliases: [],
      showError(t) { wrap.classList.add("has-error"); err.textContent = err.textContent ? err.textContent + "\n" + t : t; },
      clearError() { wrap.classList.remove("has-error"); err.textContent = ""; },
      focus() { input.focus(); },
    };
  };
  const targetField = fieldBox($("target-error-field"), targetInput, "query.target_error");
  const capField = fieldBox($("target-cap-field"), capInput, "target.spp_cap");
  FIELDS.set("query.target_error", targetField);
  FIELDS.set("target_error", targetField);
  FIELDS.set("render.target_error", targetField);
  FIELDS.set("target.spp_cap", capField);

  const syncPreset = () => {
    const v = Number(targetInput.value.trim());
    const hit = [...targetPreset.options].find((o) => o.value && Number(o.value) === v);
    targetPreset.value = hit ? hit.value : "";
  };
  targetInput.addEventListener("input", syncPreset);
  targetPreset.addEventListener("change", () => {
    if (targetPreset.value) targetInput.value = targetPreset.value; else { targetInput.select(); targetInput.focus(); }
  });

  const HELP = {
    settings: "The job renders exactly the samples per pixel, bounces and adaptive sampling set below.",
    budget: "Give the time one frame may take: the service picks samples, bounces, LOD and geometry from its " +
            "measured trade table to fit it, and shows what it chose. The sample settings are not sent.",
    target: "Give the noise you accept: the render stops once its estimated rel-MSE against the converged image " +
            "is at most this (checked after each batch), or at the sample cap. The sample settings are not sent.",
  };
  const modeInputs = [...form.querySelectorAll("input[name=quality-mode]")];
  const qualityMode = () => (modeInputs.find((r) => r.checked) || modeInputs[0]).value;
  let modeBeforeBatch = null;   // a time budget is for single jobs: the mode to go back to after a wedge
  function showQualityMode() {
    const m = qualityMode();
    $("quality").dataset.mode = m;
    document.querySelectorAll(".quality-pane").forEach((p) => { p.hidden = p.dataset.mode !== m; });
    $("quality-help").textContent = HELP[m];
    hideQualityAnswer();
  }
  function setQualityMode(m) {
    const r = modeInputs.find((x) => x.value === m && !x.disabled) || modeInputs[0];
    r.checked = true;
    showQualityMode();
  }
  modeInputs.forEach((r) => r.addEventListener("change", () => { modeBeforeBatch = null; showQualityMode(); }));

  function hideQualityAnswer() { const b = $("quality-answer"); b.hidden = true; b.replaceChildren(); b.className = "quality-answer"; }
  function showQualityAnswer(kind, ...children) {
    const b = $("quality-answer");
    b.className = "quality-answer " + kind;
    HL.fill(b, ...children);
    b.hidden = false;
  }

  /* the time budget in ms, the target, the cap: what the artist typed, checked as the API will */
  function budgetMs() {
    const v = OPT.time_budget_ms.get();
    if (v === undefined || v === null) {
      throw new SchemaForm.ClientError("query.time_budget_ms: enter the time one frame may take (ms or s), or pick another way to set the quality");
    }
    if (!(v > 0)) throw new SchemaForm.ClientError(`query.time_budget_ms: ${v} is not allowed; a time > 0`);
    return budgetUnit.value === "s" ? +(v * 1000).toPrecision(12) : v;   // 1.1 s is 1100 ms, not 1100.0000000000002
  }
  function targetError() {
    const t = targetInput.value.trim();
    const v = Number(t);
    if (t === "") throw new SchemaForm.ClientError("query.target_error: enter a rel-MSE target (preview 0.05, lookdev 0.01, final 0.002)");
    if (!Number.isFinite(v)) throw new SchemaForm.ClientError(`query.target_error: ${JSON.stringify(t)} is not a number`);
    if (!(v > 0 && v <= 1)) throw new SchemaForm.ClientError(`query.target_error: ${v} is not allowed; a rel-MSE > 0 and at most 1`);
    return v;
  }
  function sppCap() {
    const t = capInput.value.trim();
    if (t === "") return undefined;
    const v = Number(t);
    if (!Number.isInteger(v) || v < 1 || v > 1048576) {
      throw new SchemaForm.ClientError(`target.spp_cap: ${JSON.stringify(t)} is not allowed; a whole number of samples from 1 to 1048576`);
    }
    return v;
  }

  /* the query parameters of the chosen way (single jobs; a wedge or turntable carries render.target_error) */
  function qualityParams() {
    if (kind() !== "job") return {};
    const m = qualityMode();
    if (m === "budget") return { time_budget_ms: budgetMs() };
    if (m === "target") return { target_error: targetError() };
    return {};
  }

  /* the quality part of the job document: the settings (settings), the cap (target) */
  function qualityDocument(doc) {
    const m = qualityMode();
    if (m === "settings") {
      const a = adaptiveDocument();
      if (a) setPath(doc, "render.adaptive", a);
    } else if (m === "target") {
      const cap = sppCap();
      if (cap !== undefined) setPath(doc, "render.spp", cap);
      if (kind() !== "job") {   // the batch endpoints take the job as it is: the target in the document
        setPath(doc, "render.target_error", targetError());
        if (cap === undefined) setPath(doc, "render.spp", TARGET_SPP_CAP);
      }
    }
    return doc;
  }

  function qualityState() {
    return { mode: qualityMode(), budget: OPT.time_budget_ms.get(), unit: budgetUnit.value,
             target: targetInput.value, cap: capInput.value };
  }
  function setQualityState(q) {
    if (!q || typeof q !== "object") return;
    if (q.budget !== undefined) OPT.time_budget_ms.set(q.budget);
    if (q.unit === "ms" || q.unit === "s") budgetUnit.value = q.unit;
    if (typeof q.target === "string") { targetInput.value = q.target; syncPreset(); }
    if (typeof q.cap === "string") capInput.value = q.cap;
    if (q.mode) setQualityMode(q.mode);
  }
  function resetQuality() {
    OPT.time_budget_ms.reset();
    budgetUnit.value = "ms";
    targetInput.value = "0.01";
    syncPreset();
    capInput.value = "";
    setAdaptive(null);
    modeBeforeBatch = null;
    setQualityMode("settings");
  }

  /* The service's 422 for the chosen way, in plain words next to the control. */
  const num = (v) => { const x = Number(v); return Number.isFinite(x) ? String(+x.toPrecision(4)) : String(v); };
  function explainBudget(line) {
    const text = line.replace(/^(query\.)?time_budget_ms:\s*/, "");
    let m = /no setting fits a time budget of ([\d.e+-]+) ms: the fastest (?:Pareto )?setting, '([^']*)', (?:is predicted at ([\d.e+-]+) ms for this job|was measured at ([\d.e+-]+) ms)/.exec(text);
    if (m) {
      const t = Number(m[3] || m[4]);
      const need = Math.ceil(t * (1 + 5e-4));   // the answer has 4 significant digits: the true time is at most this
      const use = el("button", { type: "button", id: "budget-use-closest", text: `Use ${need} ms`,
        onclick: () => { budgetUnit.value = "ms"; OPT.time_budget_ms.set(need); OPT.time_budget_ms.clearError(); hideQualityAnswer(); } });
      return [el("p", { text: `Nothing fits ${num(m[1])} ms. The fastest setting the service knows (${m[2]}) is ` +
        (m[3] ? `predicted to take ${num(t)} ms for this job` : `measured at ${num(t)} ms`) +
        `. Allow at least ${need} ms, or set the quality another way.` }), use];
    }
    m = /no trade table has been posted for device class '([^']+)'/.exec(text);
    if (m) {
      return [el("p", { text: `The service cannot turn a time into settings yet: no trade table has been measured ` +
        `for the '${m[1]}' devices (run \`hairlook trade\` on one and \`hairlook bench post out/trade/trade.json\`). ` +
        "Use a quality target or the settings meanwhile." })];
    }
    m = /which device class\? (.*?);/.exec(text);
    if (m) {
      return [el("p", { text: `The service cannot predict render times: it does not know which device will render ` +
        `the job (${m[1]}).` })];
    }
    return [el("p", { text: "The time budget was refused: " + text })];
  }
  function explainQualityRefusal(lines, status) {
    const m = qualityMode();
    const key = m === "budget" ? /^(query\.)?time_budget_ms:/ : m === "target" ? /^(query\.|render\.)?target_error:|^target\.spp_cap:/ : null;
    if (!key) return;
    const mine = lines.filter((l) => key.test(l.trim()));
    if (!mine.length) return;
    const bare = (l) => l.trim().replace(/^[\w.]+:\s*/, "");
    if (status === "not sent") { showQualityAnswer("refused", ...mine.map((l) => el("p", { text: "Not sent: " + bare(l) }))); return; }
    const parts = m === "budget" ? mine.flatMap(explainBudget)
      : mine.map((l) => el("p", { text: "The quality target was refused: " + bare(l) }));
    showQualityAnswer("refused", ...parts);   // the service's own line is at the field
  }

  /* what the service chose for a budget, or the target the job renders to, next to the control */
  function explainAccepted(job, params) {
    if (params.time_budget_ms !== undefined && job.budget) {
      const b = job.budget;
      showQualityAnswer("ok", el("p", { text: `The service chose ${b.chosen || "a setting"} for ${num(b.budget_ms)} ms: ` +
        `predicted ${num(b.predicted_ms)} ms` + (b.predicted_error !== undefined && b.predicted_error !== null
          ? `, rel-MSE about ${num(b.predicted_error)}` : "") + "." }));
    } else if (params.target_error !== undefined) {
      showQualityAnswer("ok", el("p", { text: `Renders until the estimated rel-MSE is at most ${num(params.target_error)}, ` +
        `or ${num(sppCap() || TARGET_SPP_CAP)} samples per pixel.` }));
    }
  }

  // ---------------------------------------------------------------------------------------------- wedge
  const WEDGE_CHOICES = [];
  for (const f of JOB_FIELDS) {
    if (!["enum", "bool", "int", "number", "vec", "numOrVec"].includes(f.info.kind)) continue;
    const wedgePath = f.path.startsWith(MAT + ".") ? "material." + f.path.slice(MAT.length + 1) : f.path;
    WEDGE_CHOICES.push({ path: wedgePath, label: f.label, field: f });
  }
  for (const f of RIG_FIELDS) {
    if (["bool", "int", "number"].includes(f.info.kind)) WEDGE_CHOICES.push({ path: f.path, label: f.label, field: f });
  }
  const wedgeAxes = [];
  function wedgeAxis(i) {
    const pathSel = el("select", { id: `wedge-${i}-path`, "aria-label": `wedge axis ${i + 1} field` },
      i > 0 ? el("option", { value: "", text: "(none)" }) : null,
      WEDGE_CHOICES.map((c) => el("option", { value: c.path, text: `${c.label} — ${c.path}` })),
      el("option", { value: "custom", text: "other path…" }));
    const custom = el("input", { id: `wedge-${i}-custom`, type: "text", placeholder: "dotted path, e.g. scene.lights.0.irradiance", hidden: true, spellcheck: "false" });
    const values = el("input", { id: `wedge-${i}-values`, type: "text", placeholder: "values, e.g. 0.2, 0.5, 0.8", spellcheck: "false" });
    const hint = el("p", { class: "help" });
    const err = el("div", { class: "error-text", dataset: { errorFor: `wedge.${i}` } });
    const wrap = el("div", { class: "field wedge-axis", dataset: { path: `wedge.${i}` } },
      el("label", { for: `wedge-${i}-path`, text: `Axis ${i + 1}` + (i === 0 ? "" : " (optional)") },
         el("span", { class: "range", text: i === 0 ? " rows × columns: the last axis is the columns" : "" })),
      el("div", { class: "control" }, pathSel, custom, values), err, hint);
    const update = () => {
      custom.hidden = pathSel.value !== "custom";
      const c = WEDGE_CHOICES.find((x) => x.path === pathSel.value);
      hint.textContent = c ? ((c.field.info.options ? "one of " + c.field.info.options.join(", ") + ". " : "") +
        (SchemaForm.rangeText(c.field.info) ? "allowed " + SchemaForm.rangeText(c.field.info) + ". " : "") + c.field.info.description) : "";
      countCombos();
    };
    pathSel.addEventListener("change", update);
    values.addEventListener("input", countCombos);
    const axis = {
      path() { return pathSel.value === "custom" ? custom.value.trim() : pathSel.value; },
      values() { return splitValues(values.value); },
      set(path, vals) { pathSel.value = path; values.value = vals; update(); },
    };
    const pseudo = {
      path: `wedge.${i}`, aliases: [`wedge.${i}.path`, `wedge.${i}.values`], el: wrap,
      showError(t) { wrap.classList.add("has-error"); err.textContent = err.textContent ? err.textContent + "\n" + t : t; },
      clearError() { wrap.classList.remove("has-error"); err.textContent = ""; },
      focus() { values.focus(); },
    };
    FIELDS.set(pseudo.path, pseudo);
    pseudo.aliases.forEach((a) => FIELDS.set(a, pseudo));
    $("wedge-axes").append(wrap);
    update();
    return axis;
  }

  /* comma-separated values, commas inside [...] kept; JSON where it parses (as `hairlook wedge --set`) */
  function splitValues(text) {
    const out = [];
    let depth = 0, cur = "";
    for (const ch of text) {
      if (ch === "[" || ch === "{") depth++;
      if (ch === "]" || ch === "}") depth--;
      if (ch === "," && depth <= 0) { out.push(cur); cur = ""; } else cur += ch;
    }
    out.push(cur);
    return out.map((s) => s.trim()).filter((s) => s !== "").map((s) => { try { return JSON.parse(s); } catch (e) { return s; } });
  }
  const comboCount = el("p", { class: "muted", id: "wedge-count" });
  function countCombos() {
    if (!wedgeAxes.length) return;
    const used = wedgeAxes.filter((a) => a.path());
    const n = used.reduce((acc, a) => acc * a.values().length, used.length ? 1 : 0);
    comboCount.textContent = `${n} combination(s)` + (n > limits.max_wedge_combinations ? ` — over the service's limit of ${limits.max_wedge_combinations}` : "");
    comboCount.className = n > limits.max_wedge_combinations ? "warn" : "muted";
  }
  wedgeAxes.push(wedgeAxis(0), wedgeAxis(1));
  $("wedge-axes").append(comboCount);
  wedgeAxes[0].set("material.melanin", "0.2, 0.5, 0.8");
  countCombos();

  // ---------------------------------------------------------------------------------------------- turntable
  const TT = {};
  for (const [k, node] of Object.entries(turntableSchema.properties)) {
    const f = register(SchemaForm.makeField("turntable." + k, node, (n) => n, { label: k, aliases: [k] }), $("turntable-fields"), false);
    if (f) TT[k] = f;
  }
  if (TT.frames) TT.frames.set(12);

  // ---------------------------------------------------------------------------------------------- kind switch
  const kind = () => form.querySelector("input[name=submit-kind]:checked").value;
  function showKind() {
    const k = kind();
    document.querySelectorAll("fieldset[data-kind]").forEach((fs) => { fs.hidden = fs.dataset.kind !== k; });
    for (const name of ["tags", "time_limit_s", "max_attempts"]) OPT[name].el.hidden = k !== "job";
    const budgetRadio = $("quality-mode-budget");
    budgetRadio.disabled = k !== "job";
    budgetRadio.closest("label").title = k === "job" ? "the time one frame may take; the service picks the settings"
      : "a time budget is for single jobs; a wedge or turntable takes settings or a quality target";
    if (k !== "job" && qualityMode() === "budget") { modeBeforeBatch = "budget"; setQualityMode("settings"); }
    else if (k === "job" && modeBeforeBatch) { setQualityMode(modeBeforeBatch); modeBeforeBatch = null; }
    $("submit-button").textContent = k === "job" ? "Render" : k === "wedge" ? "Render wedge" : "Render turntable";
  }
  form.querySelectorAll("input[name=submit-kind]").forEach((r) => r.addEventListener("change", showKind));

  // ---------------------------------------------------------------------------------------------- document
  function setPath(doc, path, value) {
    const parts = path.split(".");
    let node = doc;
    parts.forEach((p, i) => {
      const key = /^\d+$/.test(p) ? +p : p;
      if (i === parts.length - 1) { node[key] = value; return; }
      if (node[key] === undefined) node[key] = /^\d+$/.test(parts[i + 1]) ? [] : {};
      node = node[key];
    });
  }
  function getPath(doc, path) {
    let node = doc;
    for (const p of path.split(".")) {
      if (node === null || typeof node !== "object") return undefined;
      node = node[/^\d+$/.test(p) ? +p : p];
    }
    return node;
  }

  /* the job document of the form: only what differs from the schema's defaults, plus the sources */
  function buildDocument() {
    const doc = { scene: { grooms: [{ source: groomSource() }] } };
    const mesh = meshSource();
    if (mesh) doc.scene.meshes = [{ source: mesh }];
    const settings = qualityMode() === "settings";
    for (const f of JOB_FIELDS) {
      if (!mesh && f.path.startsWith(M + ".")) continue;
      if (!settings && QUALITY_PATHS.has(f.path)) continue;   // a budget or a target sets these
      const v = f.value();
      if (v !== undefined) setPath(doc, f.path, v);
    }
    return lightingDocument(qualityDocument(doc));
  }

  /* a document with a rig gets the lights the rig expands into (from the service), after its own, so that it
     names exactly the lights rendered; returns the errors when the lighting is invalid */
  async function withRigLights(doc) {
    if (!doc.scene || !doc.scene.rig) return null;
    const res = await renderedLights(doc);
    if (res.errors) return res.errors;
    doc.scene.lights = [...(doc.scene.lights || []), ...res.lights.filter((lt) => lt.rig)];
    return null;
  }

  /* the form showing `doc`; `budget`: the job's time-budget answer (GET /v1/jobs/{id}), when it had one */
  function loadDocument(doc, budget) {
    JOB_FIELDS.forEach((f) => f.set(getPath(doc, f.path)));
    setAdaptive(getPath(doc, "render.adaptive"));
    const target = getPath(doc, "render.target_error");
    if (typeof target === "number") {   // a quality target: its cap in the target's pane, the settings left alone
      const spp = getPath(doc, "render.spp");
      targetInput.value = String(target);
      syncPreset();
      capInput.value = spp !== undefined && spp !== TARGET_SPP_CAP ? String(spp) : "";
      FIELDS.get("render.spp").reset();
      setQualityMode("target");
    } else if (budget && typeof budget.budget_ms === "number") {   // the settings show what the budget chose
      budgetUnit.value = "ms";
      OPT.time_budget_ms.set(budget.budget_ms);
      setQualityMode("budget");
    } else {
      setQualityMode("settings");
    }
    const lights = getPath(doc, "scene.lights");
    const rig = getPath(doc, "scene.rig");
    setRig(rig);
    setLights(Array.isArray(lights) ? lights.filter((lt) => lt && typeof lt === "object" && !lt.rig)
      : (rig ? [] : DEFAULT_LIGHTS));
    setGroomSource(getPath(doc, G + ".source"));
    const ms = getPath(doc, M + ".source");
    if (!ms) meshKind.value = "none";
    else if (ms.startsWith("builtin:")) meshKind.value = ms;
    else {
      const a = ASSET_FILE.exec(ms) || /^asset:([0-9a-f]{64})/.exec(ms);
      meshKind.value = "asset";
      if (a) { ensureAssetOption($("mesh-asset-select"), a[1], a[1].slice(0, 12)); $("mesh-asset-select").value = a[1]; }
    }
    showMeshKind();
  }

  function resetForm() {
    JOB_FIELDS.forEach((f) => f.reset());
    setRig(null);
    setLights(DEFAULT_LIGHTS);
    Object.values(OPT).forEach((f) => f.reset());
    resetQuality();
    setGroomSource(null);
    meshKind.value = "builtin:sphere";
    showMeshKind();
    clearErrors();
  }

  // ---------------------------------------------------------------------------------------------- errors
  function clearErrors() {
    new Set(FIELDS.values()).forEach((f) => f.clearError && f.clearError());
    document.querySelectorAll("[data-error-for]").forEach((e) => { e.textContent = ""; });
    $("form-errors").hidden = true;
    $("form-errors").replaceChildren();
  }

  /* the dotted path an API error line names: "render.spp: ... (got -1)", "[wedge 001 ...] render.spp: ...",
     "job.scene.grooms.0.source: ...", "query.time_budget_ms: ..." */
  function errorPath(line) {
    let s = line.trim();
    while (s.startsWith("[")) { const end = s.indexOf("] "); if (end < 0) break; s = s.slice(end + 2); }
    const m = /^([A-Za-z_][\w.*-]*):\s/.exec(s);
    if (!m) return null;
    let p = m[1];
    if (p.startsWith("job.")) p = p.slice(4);
    if (p.startsWith("body.")) p = p.slice(5);
    return p;
  }

  function fieldFor(path) {
    if (!path) return null;
    const parts = path.split(".");
    for (let k = parts.length; k > 0; k--) {
      const f = FIELDS.get(parts.slice(0, k).join("."));
      if (f) return f;
    }
    return null;
  }

  function showErrors(lines, status) {
    clearErrors();
    const unplaced = [];
    let first = null;
    for (const line of lines) {
      const path = errorPath(line);
      let f = qualityMode() === "target" && path === "render.spp" ? FIELDS.get("target.spp_cap") : fieldFor(path);
      if (f && path === G + ".source") {   // a builtin parameter out of range: mark that parameter too
        const pm = /parameter (\w+)/.exec(line);
        if (pm && BUILTIN_PARAMS[pm[1]]) BUILTIN_PARAMS[pm[1]].showError(line);
      }
      if (!f && kind() === "turntable") f = FIELDS.get("turntable." + (path || "").split(".")[0]);
      if (f) { f.showError(line); first = first || f; } else unplaced.push(line);
    }
    const box = $("form-errors");
    box.hidden = false;
    const placed = lines.length - unplaced.length;
    box.append(el("b", { text: `${status ? status + ": " : ""}${lines.length} error(s)` + (placed ? `, ${placed} shown at their fields` : "") }));
    if (unplaced.length) box.append(el("ul", {}, unplaced.map((l) => el("li", { text: l }))));
    if (first) { first.el.closest("details") && (first.el.closest("details").open = true); first.el.scrollIntoView({ block: "center" }); first.focus(); }
    explainQualityRefusal(lines, status);
  }

  /* the error lines of an API refusal: the job's own lines, the detail, or FastAPI's list of query errors
     ({"detail": [{"loc": ["query", "target_error"], "msg": ...}]}) as "target_error: msg" */
  function refusalLines(e) {
    if (e.errors.length) return e.errors;
    const d = e.body && e.body.detail;
    if (Array.isArray(d)) {
      return d.map((x) => {
        const loc = Array.isArray(x.loc) ? x.loc.filter((p, i) => !(i === 0 && (p === "query" || p === "body"))).join(".") : "";
        return (loc ? loc + ": " : "") + (x.msg || JSON.stringify(x)) + (x.input !== undefined ? ` (got ${JSON.stringify(x.input)})` : "");
      });
    }
    return [e.message];
  }

  // ---------------------------------------------------------------------------------------------- submit
  function query(params) {
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(params)) {
      if (v === undefined || v === null || v === "") continue;
      if (Array.isArray(v)) v.forEach((x) => q.append(k, x)); else q.append(k, v);
    }
    const s = q.toString();
    return s ? "?" + s : "";
  }

  async function submit(ev) {
    ev.preventDefault();
    clearErrors();
    hideQualityAnswer();
    $("budget-result").hidden = true;
    let doc, quality;
    try {
      doc = buildDocument();
      quality = qualityParams();
    } catch (e) {
      if (e instanceof SchemaForm.ClientError) { showErrors([e.message], "not sent"); return; }
      throw e;
    }
    const k = kind();
    const btn = $("submit-button");
    btn.disabled = true;
    $("submit-state").textContent = "submitting…";
    try {
      const rigErrors = await withRigLights(doc);
      if (rigErrors) { $("submit-state").textContent = "not sent"; showErrors(rigErrors, 422); return; }
      if (k === "job") {
        const params = { ...quality };
        for (const name of ["priority", "time_limit_s", "max_attempts"]) {
          const v = OPT[name].get();
          if (v !== undefined && v !== null && !(name === "priority" && v === 0) && !(name === "max_attempts" && v === 3)) params[name] = v;
        }
        const tags = (OPT.tags.get() || "").split(",").map((t) => t.trim()).filter(Boolean);
        if (tags.length) params.tag = tags;
        const job = await api("POST", "/v1/jobs" + query(params), doc);
        toast(`Job ${job.id.slice(0, 8)} queued`, "ok");
        $("submit-state").textContent = `job ${job.id.slice(0, 8)} ${job.status}`;
        HL.renderBudget($("budget-result"), job.budget);
        if (params.time_budget_ms !== undefined && !job.budget) {
          const b = $("budget-result");
          b.hidden = false;
          b.replaceChildren(el("p", { class: "muted", text: "The service did not report a time-budget choice for this job (its answer has no 'budget' field)." }));
        }
        explainAccepted(job, params);
        saveLast(doc);
        pollJobs(true);
      } else {
        const body = { job: doc };
        if (k === "wedge") {
          body.wedge = wedgeAxes.filter((a) => a.path()).map((a) => ({ path: a.path(), values: a.values() }));
        } else {
          const tt = {};
          for (const [name, f] of Object.entries(TT)) { const v = f.value(); if (v !== undefined && v !== null) tt[name] = v; }
          if (tt.frames === undefined) tt.frames = TT.frames.get();
          body.turntable = tt;
        }
        const prio = OPT.priority.get();
        const batch = await api("POST", "/v1/batches" + query({ priority: prio || undefined }), body);
        toast(`${batch.kind} of ${batch.count} job(s) queued`, "ok");
        $("submit-state").textContent = `${batch.kind} ${batch.id.slice(0, 8)}: ${batch.count} job(s)`;
        saveLast(doc);
        followBatch(batch.id);
        pollJobs(true);
      }
    } catch (e) {
      if (!(e instanceof HL.ApiError)) throw e;
      $("submit-state").textContent = `refused (${e.status || "no answer"})`;
      if (e.status === 401) { $("submit-state").textContent = "401: the service needs a valid API token"; }
      else showErrors(refusalLines(e), e.status);
    } finally {
      btn.disabled = false;
    }
  }
  form.addEventListener("submit", submit);
  $("reset-button").addEventListener("click", resetForm);
  $("json-button").addEventListener("click", () => {
    const pre = $("job-json");
    if (!pre.hidden) { pre.hidden = true; return; }
    try {
      const doc = buildDocument();
      const q = query(qualityParams());
      pre.textContent = (q ? `POST ${kind() === "job" ? "/v1/jobs" : "/v1/batches"}${q}\n` : "") + JSON.stringify(doc, null, 2);
    } catch (e) { pre.textContent = e.message; }
    pre.hidden = false;
  });

  const LAST_KEY = "hairlook.lastJob";
  const QUALITY_KEY = "hairlook.lastQuality";
  function saveLast(doc) {
    try {
      localStorage.setItem(LAST_KEY, JSON.stringify(doc));
      localStorage.setItem(QUALITY_KEY, JSON.stringify(qualityState()));
    } catch (e) { /* ignore */ }
  }

  // ---------------------------------------------------------------------------------------------- assets
  function ensureAssetOption(sel, id, label) {
    if (![...sel.options].some((o) => o.value === id)) sel.append(el("option", { value: id, text: label }));
  }
  async function loadAssets() {
    try {
      const r = await api("GET", "/v1/assets?limit=200");
      for (const a of r.assets) {
        const label = `${a.filename} (${a.id.slice(0, 8)}, ${fmt.mb(a.size)})`;
        const target = a.kind === "obj" ? [$("mesh-asset-select")] : a.kind === "hair" ? [$("groom-asset-select")]
          : [$("groom-asset-select"), $("mesh-asset-select")];
        target.forEach((s) => ensureAssetOption(s, a.id, label));
      }
    } catch (e) { /* the list is a convenience */ }
  }
  function uploader(inputId, selectId, stateId) {
    $(inputId).addEventListener("change", async () => {
      const file = $(inputId).files[0];
      if (!file) return;
      const state = $(stateId);
      state.className = "upload-state muted";
      state.textContent = `uploading ${file.name} (${fmt.mb(file.size)})…`;
      const fd = new FormData();
      fd.append("file", file, file.name);
      try {
        const a = await api("POST", "/v1/assets", fd);
        ensureAssetOption($(selectId), a.id, `${a.filename} (${a.id.slice(0, 8)}, ${fmt.mb(a.size)})`);
        $(selectId).value = a.id;
        state.className = "upload-state ok";
        state.textContent = `uploaded: ${a.source}`;
      } catch (e) {
        if (!(e instanceof HL.ApiError)) throw e;
        state.className = "upload-state error-text";
        state.textContent = `${e.status || ""} ${e.message}`;
      }
      $(inputId).value = "";
    });
  }
  uploader("groom-upload", "groom-asset-select", "groom-upload-state");
  uploader("mesh-upload", "mesh-asset-select", "mesh-upload-state");

  // ---------------------------------------------------------------------------------------------- job list
  const rows = new Map();
  let nextCursor = null, pollTimer = null, polling = false;
  const picked = { a: null, b: null };

  function jobLabel(j) {
    const doc = j.tags.find((t) => !/^(wedge|turntable|frame:\d+|wedge:\d+)$/.test(t));
    return doc || "";
  }

  function makeRow(j) {
    const tr = el("tr", { dataset: { jobId: j.id }, class: "job-row" });
    const a = el("input", { type: "radio", name: "pick-a", "aria-label": "compare A", onchange: () => { picked.a = j.id; updateCompare(); } });
    const b = el("input", { type: "radio", name: "pick-b", "aria-label": "compare B", onchange: () => { picked.b = j.id; updateCompare(); } });
    const thumb = el("div", { class: "thumb" });
    const info = el("td", { class: "job-info" });
    const status = el("td", { class: "job-status" });
    const bar = el("div", { class: "bar" });
    const pct = el("span", { class: "pct" });
    const prog = el("td", {}, el("div", { class: "progress", role: "progressbar", "aria-valuemin": "0", "aria-valuemax": "100" }, bar, pct));
    const actions = el("td", { class: "actions" });
    tr.append(el("td", {}, a), el("td", {}, b), el("td", {}, el("a", { href: "/jobs/" + j.id }, thumb)), info, status, prog, actions);
    const row = { tr, a, b, thumb, info, status, bar, pct, prog: prog.firstChild, actions, key: "" };
    rows.set(j.id, row);
    return row;
  }

  function updateRow(row, j) {
    const key = [j.status, j.progress, j.attempts, j.error, Object.keys(j.outputs).length, j.cancel_requested].join("|");
    row.job = j;
    row.tr.dataset.status = j.status;
    const p = j.status === "succeeded" ? 1 : (j.progress || 0);
    row.bar.style.width = (p * 100).toFixed(1) + "%";
    row.pct.textContent = fmt.pct(p);
    row.prog.setAttribute("aria-valuenow", String(Math.round(p * 100)));
    row.prog.className = "progress " + j.status;
    if (key === row.key) { return; }
    row.key = key;
    row.a.disabled = row.b.disabled = j.status !== "succeeded";
    if (j.outputs["preview.png"] && !row.thumb.querySelector("img")) {
      row.thumb.replaceChildren(el("img", { src: j.outputs["preview.png"], alt: "preview " + j.id.slice(0, 8) }));
    } else if (!j.outputs["preview.png"]) {
      row.thumb.replaceChildren(el("span", { class: "thumb-empty " + j.status }));
    }
    const label = jobLabel(j);
    HL.fill(row.info,
      el("a", { href: "/jobs/" + j.id, class: "job-link" }, el("code", { text: j.id.slice(0, 8) })),
      label ? el("span", { class: "tag", text: label }) : null,
      j.batch_id ? el("span", { class: "tag batch", text: j.tags.find((t) => t === "wedge" || t === "turntable") || "batch" }) : null,
      el("div", { class: "muted small", text: [fmt.ago(j.created_at), j.device, j.attempts > 1 ? `attempt ${j.attempts}/${j.max_attempts}` : "",
        j.finished_at && j.started_at ? fmt.duration(j.started_at, j.finished_at) : ""].filter(Boolean).join(" · ") }),
      j.error ? el("div", { class: "error-text job-error", text: (j.error_kind ? j.error_kind + ": " : "") + j.error }) : null);
    row.status.replaceChildren(HL.statusBadge(j.cancel_requested && !FINAL.has(j.status) ? "canceling" : j.status));
    const acts = [];
    if (!FINAL.has(j.status)) acts.push(el("button", { type: "button", class: "cancel", text: "Cancel", onclick: () => act(j.id, "cancel") }));
    if (j.status === "failed" || j.status === "canceled") acts.push(el("button", { type: "button", class: "retry", text: "Retry", onclick: () => act(j.id, "retry") }));
    acts.push(el("button", { type: "button", class: "edit", text: "Edit", title: "load this job into the form", onclick: () => editJob(j.id) }));
    row.actions.replaceChildren(...acts);
  }

  async function act(id, what) {
    try {
      await api("POST", `/v1/jobs/${id}/${what}`);
      toast(`${what === "cancel" ? "Cancel requested for" : "Retrying"} ${id.slice(0, 8)}`, "ok");
    } catch (e) {
      if (!(e instanceof HL.ApiError)) throw e;
      if (e.status !== 401) toast(`${what} ${id.slice(0, 8)}: ${e.status} ${e.message}`, "error");
    }
    pollJobs(true);
  }

  async function editJob(id) {
    try {
      const j = await api("GET", "/v1/jobs/" + id);
      loadDocument(j.document || {}, j.budget);
      toast(`Loaded job ${id.slice(0, 8)} into the form`);
      form.scrollIntoView({ block: "start" });
    } catch (e) { if (e instanceof HL.ApiError) toast(e.message, "error"); else throw e; }
  }

  function updateCompare() {
    const btn = $("compare-button");
    btn.disabled = !(picked.a && picked.b && picked.a !== picked.b);
  }
  $("compare-button").addEventListener("click", () => {
    if (picked.a && picked.b) location.href = `/jobs/${picked.a}?compare=${picked.b}`;
  });

  async function pollJobs(now) {
    if (polling) return;
    clearTimeout(pollTimer);
    polling = true;
    let active = false;
    try {
      const r = await api("GET", "/v1/jobs" + query({ limit: 50, status: $("filter-status").value, tag: $("filter-tag").value.trim() }));
      const body = $("jobs-body");
      const seen = new Set();
      r.jobs.forEach((j, i) => {
        seen.add(j.id);
        const row = rows.get(j.id) || makeRow(j);
        updateRow(row, j);
        if (body.children[i] !== row.tr) body.insertBefore(row.tr, body.children[i] || null);
        if (!FINAL.has(j.status)) active = true;
      });
      for (const [id, row] of rows) if (!seen.has(id) && !row.older) { row.tr.remove(); rows.delete(id); }
      nextCursor = r.next_cursor;
      $("jobs-more").hidden = !nextCursor;
      $("jobs-empty").hidden = r.jobs.length > 0;
    } catch (e) {
      if (!(e instanceof HL.ApiError)) throw e;
    } finally {
      polling = false;
      pollTimer = setTimeout(pollJobs, active ? 700 : 3000);
    }
    void now;
  }
  $("filter-status").addEventListener("change", () => { rows.forEach((r) => r.tr.remove()); rows.clear(); pollJobs(true); });
  $("filter-tag").addEventListener("change", () => { rows.forEach((r) => r.tr.remove()); rows.clear(); pollJobs(true); });
  $("jobs-more").addEventListener("click", async () => {
    if (!nextCursor) return;
    const r = await api("GET", "/v1/jobs" + query({ limit: 50, cursor: nextCursor, status: $("filter-status").value, tag: $("filter-tag").value.trim() }));
    for (const j of r.jobs) {
      if (rows.has(j.id)) continue;
      const row = makeRow(j);
      row.older = true;
      updateRow(row, j);
      $("jobs-body").append(row.tr);
    }
    nextCursor = r.next_cursor;
    $("jobs-more").hidden = !nextCursor;
  });

  // ---------------------------------------------------------------------------------------------- batches
  const BATCH_KEY = "hairlook.lastBatch";
  let batchTimer = null, player = null;

  function followBatch(id) {
    try { localStorage.setItem(BATCH_KEY, id); } catch (e) { /* ignore */ }
    clearTimeout(batchTimer);
    if (player) { clearInterval(player.timer); player = null; }
    $("batch-card").hidden = false;
    $("batch-card").dataset.batchId = id;
    $("batch-result").replaceChildren();
    pollBatch(id);
  }

  async function pollBatch(id) {
    let b;
    try { b = await api("GET", "/v1/batches/" + id); } catch (e) {
      if (!(e instanceof HL.ApiError)) throw e;
      if (e.status === 404) { $("batch-card").hidden = true; try { localStorage.removeItem(BATCH_KEY); } catch (x) { /* ignore */ } return; }
      batchTimer = setTimeout(() => pollBatch(id), 2000);
      return;
    }
    if ($("batch-card").dataset.batchId !== id) return;
    const ended = [...FINAL].reduce((n, s) => n + (b.counts[s] || 0), 0);
    $("batch-title").textContent = `${b.kind === "wedge" ? "Wedge" : "Turntable"} ${id.slice(0, 8)}`;
    $("batch-state").textContent = `${ended} / ${b.count} ended` + (b.counts.failed ? `, ${b.counts.failed} failed` : "") + (b.done ? " — done" : "");
    $("batch-bar").style.width = (100 * ended / Math.max(1, b.count)).toFixed(1) + "%";
    $("batch-jobs").replaceChildren(...b.jobs.map((j) => el("a", { href: j.url ? "/jobs/" + j.job_id : "#", class: "chip " + (j.status || ""), title: j.error || j.status || "" },
      el("span", { text: j.label || `#${j.index}` }), el("span", { class: "muted", text: " " + (j.status || "") }))));
    if (!b.done) { batchTimer = setTimeout(() => pollBatch(id), 800); return; }
    showBatchResult(b);
  }

  function showBatchResult(b) {
    const box = $("batch-result");
    if (box.dataset.shown === b.id) return;
    box.dataset.shown = b.id;
    const parts = [];
    if (b.contact_sheet) {
      parts.push(el("h3", { text: "Contact sheet" }),
        el("a", { href: b.contact_sheet, target: "_blank" }, el("img", { id: "contact-sheet", class: "sheet", src: b.contact_sheet + "?t=" + Date.now(), alt: "contact sheet of batch " + b.id,
          onload: (e) => { const im = e.target; if (im.naturalWidth < 480) im.style.width = Math.min(2 * im.naturalWidth, 960) + "px"; } })));
    }
    if (b.kind === "turntable") {
      const frames = b.jobs.map((j) => j.status === "succeeded" ? `/v1/jobs/${j.job_id}/outputs/preview.png` : null);
      const fps = (b.turntable && b.turntable.fps) || 24;
      const img = el("img", { id: "turntable-frame", class: "frame", alt: "turntable frame" });
      const scrub = el("input", { type: "range", id: "turntable-scrub", min: 0, max: frames.length - 1, value: 0, "aria-label": "frame" });
      const label = el("span", { id: "turntable-label", class: "muted" });
      const play = el("button", { type: "button", id: "turntable-play", text: "Pause" });
      const cache = frames.map((src) => { if (!src) return null; const im = new Image(); im.src = src; return im; });
      player = { i: 0, timer: null };
      const show = (i) => {
        player.i = i;
        scrub.value = i;
        const job = b.jobs[i];
        label.textContent = `frame ${i + 1}/${frames.length}` + (job.angle !== undefined ? ` · ${(+job.angle).toFixed(1)}°` : "") + (frames[i] ? "" : ` · ${job.status}`);
        if (frames[i]) { img.src = cache[i].src; img.classList.remove("missing"); } else { img.removeAttribute("src"); img.classList.add("missing"); }
        img.dataset.frame = String(i);
      };
      const start = () => { player.timer = setInterval(() => show((player.i + 1) % frames.length), 1000 / fps); play.textContent = "Pause"; };
      const stop = () => { clearInterval(player.timer); player.timer = null; play.textContent = "Play"; };
      play.addEventListener("click", () => (player.timer ? stop() : start()));
      scrub.addEventListener("input", () => { stop(); show(+scrub.value); });
      show(0);
      start();
      parts.push(el("h3", { text: "Turntable" }), el("div", { class: "player" }, img),
        el("div", { class: "player-controls" }, play, scrub, label),
        el("div", { class: "downloads" },
          b.animation ? el("a", { id: "turntable-gif", class: "button", href: b.animation, download: "turntable.gif" }, "Download GIF") : el("span", { class: "muted", text: "no GIF" }),
          b.animation_webp ? el("a", { class: "button", href: b.animation_webp, download: "turntable.webp" }, "Download WebP") : null));
    }
    box.replaceChildren(...parts);
  }

  // ---------------------------------------------------------------------------------------------- start
  resetForm();
  showKind();
  showGroomKind();
  loadAssets();
  const from = new URLSearchParams(location.search).get("from");
  if (from) editJob(from);
  else {
    try {
      const last = localStorage.getItem(LAST_KEY);
      if (last) loadDocument(JSON.parse(last));
      const q = localStorage.getItem(QUALITY_KEY);
      if (last && q) setQualityState(JSON.parse(q));
    } catch (e) { /* ignore */ }
  }
  try { const lastBatch = localStorage.getItem(BATCH_KEY); if (lastBatch) followBatch(lastBatch); } catch (e) { /* ignore */ }
  pollJobs(true);
  window.hairlookForm = { buildDocument, loadDocument, fields: FIELDS };
})();
