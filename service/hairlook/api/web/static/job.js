/* The job page: live status (server-sent events), the progressive preview while the job renders (each `preview`
   event's image replaces the last in place), the preview of any AOV at an exposure, metrics, downloads and the A/B
   compare (slider, difference, heat map) with any other succeeded job. */
"use strict";

(() => {
  const { api, el, fmt, FINAL, toast } = HL;
  const $ = (id) => document.getElementById(id);
  const jobId = $("job-root").dataset.jobId;
  const params = new URLSearchParams(location.search);
  const view = { aov: params.get("aov") || "beauty", exposure: Number(params.get("exposure")) || 0, zoom: "fit",
                 compare: params.get("compare") || "", mode: "off", wipe: 50, gain: 4 };
  let job = null, aovs = null, bAovs = null, events = null;

  // ---------------------------------------------------------------------------------------------- status
  function showJob(j) {
    job = j;
    const st = $("job-status");
    st.className = "status " + j.status;
    st.textContent = j.cancel_requested && !FINAL.has(j.status) ? "canceling" : j.status;
    const p = j.status === "succeeded" ? 1 : (j.progress || 0);
    $("job-bar").style.width = (p * 100).toFixed(1) + "%";
    $("job-pct").textContent = fmt.pct(p);
    $("job-progress-wrap").className = "progress " + j.status;
    $("job-cancel").hidden = FINAL.has(j.status);
    $("job-retry").hidden = !(j.status === "failed" || j.status === "canceled");
    const facts = [
      ["created", fmt.ago(j.created_at)],
      ["ran", j.started_at ? fmt.duration(j.started_at, j.finished_at) : ""],
      ["device", j.device || ""], ["worker", j.worker || ""],
      ["attempts", `${j.attempts}/${j.max_attempts}`], ["priority", String(j.priority)],
      ["tags", (j.tags || []).join(", ")],
    ];
    HL.fill($("job-facts"), ...facts.filter(([, v]) => v).map(([k, v]) => el("span", {}, el("span", { class: "muted", text: k + " " }), el("b", { text: v }))),
      j.batch_id ? el("span", {}, el("span", { class: "muted", text: "batch " }), el("code", { text: j.batch_id.slice(0, 8) })) : null);
    const err = $("job-error");
    err.hidden = !j.error;
    err.textContent = j.error ? `${j.error_kind ? j.error_kind + ": " : ""}${j.error}` : "";
    HL.renderBudget($("job-budget"), j.budget);
    if (j.document) $("job-document").textContent = JSON.stringify(j.document, null, 2);
    showDownloads(j);
  }

  async function refresh() {
    const j = await api("GET", "/v1/jobs/" + jobId);
    showJob(j);
    if (j.status === "succeeded") { await loadViewer(); loadMetrics(j); }
    else if (!FINAL.has(j.status)) follow();
    else { dropProgress(); $("viewer-note").textContent = `The job ${j.status}; there is nothing to show.`; }
  }

  function follow() {
    if (events) return;
    events = new EventSource(`/v1/jobs/${jobId}/events`);
    const onEvent = (ev) => {
      const d = JSON.parse(ev.data);
      showJob(Object.assign({}, job, d));
      if (FINAL.has(d.status)) { events.close(); events = null; refresh(); }
    };
    events.addEventListener("status", onEvent);
    events.addEventListener("progress", onEvent);
    events.addEventListener("preview", (ev) => showProgress(JSON.parse(ev.data)));
    events.onerror = () => {   // the stream dropped: fall back to polling until the job ends
      if (events) { events.close(); events = null; }
      setTimeout(() => { if (!job || !FINAL.has(job.status)) refresh(); }, 1500);
    };
  }

  async function act(what) {
    try {
      showJob(Object.assign(await api("POST", `/v1/jobs/${jobId}/${what}`), { document: job.document }));
      toast(what === "cancel" ? "Cancel requested" : "Queued again", "ok");
      if (what === "retry") { resetViewer(); follow(); }
    } catch (e) {
      if (!(e instanceof HL.ApiError)) throw e;
      if (e.status !== 401) toast(`${what}: ${e.status} ${e.message}`, "error");
    }
  }
  $("job-cancel").addEventListener("click", () => act("cancel"));
  $("job-retry").addEventListener("click", () => act("retry"));

  function showDownloads(j) {
    const names = Object.keys(j.outputs || {});
    $("downloads").replaceChildren(...(names.length ? names.map((n) => el("li", {},
      el("a", { href: j.outputs[n], download: n, id: "download-" + n.replace(/\W/g, "-") }, n))) : [el("li", { class: "muted", text: "once the job has succeeded" })]));
  }

  // ---------------------------------------------------------------------------------------------- viewer
  const AOV_LABELS = { beauty: "Beauty", denoised: "Denoised", albedo: "Albedo", specular_albedo: "Specular albedo",
                       normal: "Normal", depth: "Depth", roughness: "Roughness", ids: "Strand ids", model_ids: "Groom ids", alpha: "Alpha" };
  const previewUrl = (id, aov, exposure) => `/v1/jobs/${id}/preview?aov=${encodeURIComponent(aov)}&exposure=${exposure}`;

  // the progressive preview: the beauty so far (sRGB at exposure 0, as render.png), until the result replaces it
  let live = 0, liveAttempt = 0;      // samples and attempt of the progressive preview shown (0: none)
  function showProgress(d) {
    if (aovs || (job && FINAL.has(job.status))) return;                      // the result is shown
    if (d.attempt === liveAttempt && d.spp <= live) return;                  // a newer one is
    live = d.spp; liveAttempt = d.attempt;
    const img = $("preview");
    img.classList.toggle("pixelated", d.width < 256);
    $("stage").classList.add("fit");
    $("exposure").disabled = $("exposure-value").disabled = true;   // the preview is at exposure 0
    setImage(img, d.url, () => {
      img.dataset.spp = String(d.spp);
      img.dataset.progress = "true";
      $("viewer-note").hidden = false;
      $("viewer-note").textContent = `Rendering: ${d.spp} of ${d.spp_total} samples per pixel so far (a progressive ` +
        "preview at exposure 0; the result replaces it)";
    });
  }

  function dropProgress() {
    const img = $("preview");
    if (!live && img.dataset.progress !== "true") return;
    live = 0; liveAttempt = 0;
    delete img.dataset.want;
    delete img.dataset.spp;
    delete img.dataset.progress;
    img.removeAttribute("src");
  }

  function resetViewer() {
    aovs = null;
    dropProgress();
    $("preview").removeAttribute("src");
    $("aov-tabs").replaceChildren();
    $("viewer-note").hidden = false;
    $("viewer-note").textContent = "Waiting for the render…";
  }

  async function loadViewer() {
    aovs = await api("GET", `/v1/jobs/${jobId}/aovs`);
    const names = aovs.aovs.map((a) => a.name);
    if (!names.includes(view.aov)) view.aov = "beauty";
    $("aov-tabs").replaceChildren(...aovs.aovs.map((a) => el("button", {
      type: "button", role: "tab", class: "tab" + (a.name === view.aov ? " active" : ""), dataset: { aov: a.name },
      title: a.channels.join(", ") + (a.exposure ? " (exposure applies)" : ""), text: AOV_LABELS[a.name] || a.name,
      onclick: () => { view.aov = a.name; [...$("aov-tabs").children].forEach((t) => t.classList.toggle("active", t.dataset.aov === a.name)); update(); },
    })));
    live = 0; liveAttempt = 0;
    $("viewer-note").hidden = true;
    await loadCompareChoices();
    update();
  }

  function setImage(img, src, onShown) {
    if (img.dataset.want === src) return;
    img.dataset.want = src;
    img.classList.add("loading");
    const probe = new Image();
    probe.onload = () => {
      if (img.dataset.want !== src) return;
      img.src = src; img.dataset.loaded = src; img.classList.remove("loading");
      if (onShown) onShown(); else { delete img.dataset.progress; delete img.dataset.spp; }
    };
    probe.onerror = () => { if (img.dataset.want === src) img.classList.remove("loading"); };
    probe.src = src;
  }

  let timer = null;
  function update() {
    clearTimeout(timer);
    timer = setTimeout(apply, 40);
  }

  function apply() {
    if (!aovs) return;
    const img = $("preview");
    setImage(img, previewUrl(jobId, view.aov, view.exposure));
    const colour = (aovs.aovs.find((a) => a.name === view.aov) || {}).exposure;
    $("exposure").disabled = $("exposure-value").disabled = !colour;
    const scale = view.zoom === "fit" ? null : Number(view.zoom);
    const w = scale ? aovs.width * scale + "px" : "";
    for (const i of [img, $("preview-b"), $("diff")]) { i.style.width = w; i.classList.toggle("pixelated", !!scale || aovs.width < 256); }
    $("stage").classList.toggle("fit", !scale);
    applyCompare();
    const u = new URL(location.href);
    u.searchParams.set("aov", view.aov);
    if (view.exposure) u.searchParams.set("exposure", view.exposure); else u.searchParams.delete("exposure");
    if (view.compare) u.searchParams.set("compare", view.compare); else u.searchParams.delete("compare");
    history.replaceState(null, "", u);
  }

  function setExposure(v, from) {
    if (!Number.isFinite(v)) return;
    v = Math.max(-20, Math.min(20, Math.round(v * 100) / 100));
    view.exposure = v;
    if (from !== "slider") $("exposure").value = String(v);
    if (from !== "text") $("exposure-value").value = (v > 0 ? "+" : "") + v.toFixed(1);
    update();
  }
  $("exposure").addEventListener("input", () => setExposure(Number($("exposure").value), "slider"));
  $("exposure-value").addEventListener("change", () => setExposure(Number($("exposure-value").value.replace("+", "")), "text"));
  $("exposure-reset").addEventListener("click", () => setExposure(0));
  $("zoom").addEventListener("change", () => { view.zoom = $("zoom").value; update(); });
  document.addEventListener("keydown", (e) => {
    if (e.target.matches("input, select, textarea")) return;
    if (e.key === "+" || e.key === "=") setExposure(view.exposure + 0.5);
    if (e.key === "-") setExposure(view.exposure - 0.5);
    if (e.key === "0") setExposure(0);
  });

  // pixel readout: the display value under the cursor (8-bit sRGB of the shown image)
  const canvas = document.createElement("canvas");
  $("stage").addEventListener("mousemove", (e) => {
    const img = $("preview");
    if (!img.naturalWidth) return;
    const r = img.getBoundingClientRect();
    const x = Math.floor((e.clientX - r.left) / r.width * img.naturalWidth);
    const y = Math.floor((e.clientY - r.top) / r.height * img.naturalHeight);
    if (x < 0 || y < 0 || x >= img.naturalWidth || y >= img.naturalHeight) return;
    canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
    const ctx = canvas.getContext("2d", { willReadFrequently: true });
    ctx.drawImage(img, 0, 0);
    const p = ctx.getImageData(x, y, 1, 1).data;
    $("pixel-readout").textContent = `x ${x}, y ${y} · display RGB ${p[0]} ${p[1]} ${p[2]}`;
  });

  // ---------------------------------------------------------------------------------------------- compare
  async function loadCompareChoices() {
    const sel = $("compare-with");
    let r;
    try { r = await api("GET", "/v1/jobs?status=succeeded&limit=200"); } catch (e) { return; }
    const opts = r.jobs.filter((j) => j.id !== jobId).map((j) => {
      const label = j.tags.find((t) => !/^(wedge|turntable)$/.test(t)) || "";
      return el("option", { value: j.id, text: `${j.id.slice(0, 8)} ${label} (${fmt.ago(j.finished_at)})` });
    });
    sel.replaceChildren(el("option", { value: "", text: "(pick a succeeded job)" }), ...opts);
    if (view.compare && ![...sel.options].some((o) => o.value === view.compare)) {
      sel.append(el("option", { value: view.compare, text: view.compare.slice(0, 8) }));
    }
    sel.value = view.compare;
    if (view.compare && view.mode === "off") setMode("wipe");
    else await chooseB(view.compare);
  }

  async function chooseB(id) {
    view.compare = id;
    bAovs = null;
    $("compare-error").textContent = "";
    $("compare-stats").textContent = "";
    if (!id) { applyCompare(); return; }
    try {
      bAovs = await api("GET", `/v1/jobs/${id}/aovs`);
    } catch (e) {
      if (!(e instanceof HL.ApiError)) throw e;
      $("compare-error").textContent = `B: ${e.status} ${e.message}`;
    }
    applyCompare();
  }
  $("compare-with").addEventListener("change", () => chooseB($("compare-with").value).then(update));

  function setMode(m) {
    view.mode = m;
    const r = document.querySelector(`input[name=compare-mode][value=${m}]`);
    if (r) r.checked = true;
    chooseB(view.compare).then(update);
  }
  document.querySelectorAll("input[name=compare-mode]").forEach((r) => r.addEventListener("change", () => { view.mode = r.value; update(); }));
  $("wipe-pos").addEventListener("input", () => { view.wipe = Number($("wipe-pos").value); applyWipe(); });
  $("diff-gain").addEventListener("change", () => { view.gain = Number($("diff-gain").value); update(); });

  // drag on the image to move the slider
  let dragging = false;
  const dragTo = (e) => {
    const r = $("preview").getBoundingClientRect();
    view.wipe = Math.max(0, Math.min(100, (e.clientX - r.left) / r.width * 100));
    $("wipe-pos").value = String(Math.round(view.wipe));
    applyWipe();
  };
  $("stage").addEventListener("pointerdown", (e) => { if (view.mode === "wipe") { dragging = true; $("stage").setPointerCapture(e.pointerId); dragTo(e); } });
  $("stage").addEventListener("pointermove", (e) => { if (dragging) dragTo(e); });
  $("stage").addEventListener("pointerup", () => { dragging = false; });

  function applyWipe() {
    $("wipe").style.clipPath = `inset(0 0 0 ${view.wipe}%)`;
    $("wipe-line").style.left = view.wipe + "%";
  }

  let lastStats = "";
  async function applyCompare() {
    const mode = view.compare && bAovs ? view.mode : "off";
    const wipe = $("wipe"), line = $("wipe-line"), diff = $("diff");
    wipe.hidden = line.hidden = $("label-a").hidden = $("label-b").hidden = mode !== "wipe";
    diff.hidden = !(mode === "diff" || mode === "heat");
    $("wipe-controls").hidden = !view.compare;
    if (!view.compare || !bAovs) return;
    const bHas = bAovs.aovs.some((a) => a.name === view.aov);
    if (!bHas) { $("compare-error").textContent = `B has no ${view.aov} view`; wipe.hidden = line.hidden = diff.hidden = true; return; }
    if (bAovs.width !== aovs.width || bAovs.height !== aovs.height) {
      $("compare-error").textContent = `A is ${aovs.width}x${aovs.height} and B is ${bAovs.width}x${bAovs.height}: only renders of the same size can be compared`;
      wipe.hidden = line.hidden = diff.hidden = true;
      return;
    }
    $("compare-error").textContent = "";
    if (mode === "wipe") { setImage($("preview-b"), previewUrl(view.compare, view.aov, view.exposure)); applyWipe(); }
    const q = `a=${jobId}&b=${view.compare}&aov=${view.aov}&exposure=${view.exposure}`;
    if (mode === "diff" || mode === "heat") setImage(diff, `/v1/compare.png?${q}&mode=${mode}&gain=${view.gain}`);
    if (q !== lastStats) {
      lastStats = q;
      try {
        const s = await api("GET", "/v1/compare?" + q);
        $("compare-stats").textContent = `A ${jobId.slice(0, 8)} vs B ${view.compare.slice(0, 8)} (${view.aov}): RMSE ${fmt.num(s.rmse)} · mean |A−B| ${fmt.num(s.mean_abs)} · max ${fmt.num(s.max_abs)} · ` +
          `${(s.differing_pixels * 100).toFixed(1)} % of pixels differ · PSNR ${s.psnr_db === null ? "∞ (identical)" : s.psnr_db.toFixed(1) + " dB"}`;
      } catch (e) {
        if (!(e instanceof HL.ApiError)) throw e;
        $("compare-error").textContent = `${e.status} ${e.message}`;
        lastStats = "";
      }
    }
  }

  // ---------------------------------------------------------------------------------------------- metrics
  function table(title, rows, id) {
    const body = rows.filter((r) => r && r[1] !== undefined && r[1] !== null && r[1] !== "").map(([k, v]) => el("tr", {}, el("th", { text: k }), el("td", { text: String(v) })));
    if (!body.length) return null;
    return el("div", { class: "metrics-block" }, el("h3", { text: title }), el("table", { class: "kv", id }, el("tbody", {}, body)));
  }

  async function loadMetrics(j) {
    const url = j.outputs && j.outputs["metrics.json"];
    if (!url) return;
    let m;
    try { m = await api("GET", url); } catch (e) { return; }
    const t = m.timings_ms || {}, mem = m.memory_bytes || {}, c = m.counts || {}, d = m.device || {}, r = m.render || {};
    const blocks = [
      table("Render", [
        ["device", d.name], ["backend", [d.backend, d.type].filter(Boolean).join(", ")], ["driver", d.driver],
        ["native LSS", d.native_lss === undefined ? undefined : (d.native_lss ? "yes" : "no")],
        ["geometry mode", m.requested_geometry_mode && m.requested_geometry_mode !== m.geometry_mode ? `${m.geometry_mode} (asked: ${m.requested_geometry_mode})` : m.geometry_mode],
        ["resolution", r.width ? `${r.width} × ${r.height}` : undefined], ["spp", r.spp],
        ["bounces (hair / opaque)", r.max_bounces !== undefined ? `${r.max_bounces} / ${r.max_opaque_bounces}` : undefined],
        ["materials", (m.materials || []).join(", ")],
      ], "metrics-render"),
      table("Acceleration structures", [
        ["BLAS build", t.blas_build !== undefined ? fmt.ms(t.blas_build) : undefined],
        ["AS build (wall)", t.as_build_wall !== undefined ? fmt.ms(t.as_build_wall) : undefined],
        ["TLAS build", t.tlas_build !== undefined ? fmt.ms(t.tlas_build) : undefined],
        ["hair BLAS", mem.hair_blas !== undefined ? fmt.mb(mem.hair_blas) : undefined],
        ["hair BLAS per segment", mem.hair_blas_per_segment !== undefined ? mem.hair_blas_per_segment.toFixed(1) + " B" : undefined],
        ["hair BLAS before compaction", mem.hair_blas_build !== undefined ? fmt.mb(mem.hair_blas_build) : undefined],
        ["mesh BLAS", mem.mesh_blas !== undefined ? fmt.mb(mem.mesh_blas) : undefined],
        ["hair build input", mem.hair_build_input !== undefined ? fmt.mb(mem.hair_build_input) : undefined],
        ["device peak", mem.device_peak !== undefined ? fmt.mb(mem.device_peak) : undefined],
      ], "metrics-blas"),
      table("Passes and timings", Object.entries(t).filter(([, v]) => typeof v === "number").map(([k, v]) => [k.replace(/_/g, " "), fmt.ms(v)]), "metrics-timings"),
      table("Counts", Object.entries(c).map(([k, v]) => [k.replace(/_/g, " "), fmt.num(v)]), "metrics-counts"),
      j.timings ? table("Service (wall seconds)", Object.entries(j.timings).filter(([, v]) => typeof v === "number").map(([k, v]) => [k, v.toFixed(2) + " s"]), "metrics-service") : null,
      (m.skipped || []).length ? el("div", { class: "metrics-block" }, el("h3", { text: "Skipped" }), el("ul", {}, m.skipped.map((s) => el("li", { text: s })))) : null,
      (m.savings || []).length ? el("div", { class: "metrics-block" }, el("h3", { text: "Savings" }), el("ul", {}, m.savings.map((s) => el("li", { text: typeof s === "string" ? s : JSON.stringify(s) })))) : null,
    ];
    $("metrics").replaceChildren(...blocks.filter(Boolean));
  }

  // ---------------------------------------------------------------------------------------------- start
  setExposure(view.exposure);
  refresh().catch((e) => { $("viewer-note").textContent = e.message; });
})();
