/* ESPADA studio: overview of every episode's labels, the episode view (frames, signals, label editing),
 * saving seeds, propagating from the page, tracking keyframes. Plain JS, no dependencies. */
(function () {
  "use strict";
  var T = window.EspadaTimeline;
  var LABELS = ["casual", "precision"];
  var ROW_H = 40;
  var stats = (window.__studioStats = { firstRender: null, steps: [], overviewLoads: 0 });

  function $(id) { return document.getElementById(id); }
  function el(tag, cls, text) {
    var e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function api(path, body) {
    var opts = body === undefined ? {} : {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
    };
    return fetch(path, opts).then(function (r) {
      if (r.status === 401) signedOut();
      return r.json().then(function (doc) {
        if (!r.ok) throw new Error(doc.error || r.statusText);
        return doc;
      });
    });
  }
  // The API answers 401 without the cookie the printed address (with ?token=) sets: say so, once.
  var signedOutShown = false;
  function signedOut() {
    if (signedOutShown) return;
    signedOutShown = true;
    closeFrameStores();
    notice("Not signed in to this studio: open the address it printed in its terminal (it ends in ?token=…).");
  }
  function costText(pct) { return pct === null || pct === undefined ? "–" : Math.round(pct) + "%"; }
  function fmt(v, d) { return v === null || v === undefined ? "–" : Number(v).toFixed(d); }
  function notice(msg, actions) {
    var n = $("notice");
    n.textContent = msg;
    (actions || []).forEach(function (a) {
      var b = el("button", "", a[0]);
      b.onclick = a[1];
      n.appendChild(b);
    });
    n.hidden = !msg;
  }

  // -- state -----------------------------------------------------------------------------------------
  var state = {
    overview: null, order: [], view: null, suggested: null,
    ep: null, edit: null, history: [], future: [], cursor: 0, playing: false, dirty: false,
    tool: null, keyframes: [], entities: [], kfFile: "",
  };

  // -- jobs ------------------------------------------------------------------------------------------
  var pollTimer = null;
  function showJob(job) {
    var box = $("job");
    box.className = job.state === "running" || job.state === "queued" ? "running" : job.state;
    var pct = job.total ? Math.round((100 * job.done) / job.total) : 0;
    $("job-text").textContent = job.error ? job.kind + " failed: " + job.error : job.message;
    $("job-text").title = $("job-text").textContent;
    $("job-bar").firstChild.style.width = pct + "%";
  }
  function watchJob(job, then) {
    showJob(job);
    if (pollTimer) clearTimeout(pollTimer);
    (function poll() {
      api("/api/jobs/" + job.id).then(function (j) {
        showJob(j);
        if (j.state === "done" || j.state === "failed") {
          pollTimer = null;
          if (then) then(j);
          return;
        }
        pollTimer = setTimeout(poll, 250);
      }).catch(function (e) { $("job-text").textContent = "lost the server: " + e.message; });
    })();
  }
  function propagate() {
    if (state.dirty && !confirm("This episode has unsaved label changes; propagate from the saved seeds anyway?")) return;
    api("/api/propagate", {}).then(function (job) {
      watchJob(job, function (j) {
        if (j.state === "done") refreshAll();
      });
    }).catch(function (e) { notice("propagate: " + e.message); });
  }
  function suggest() {
    var video = $("suggest-video").checked ? 1 : 0;
    api("/api/suggest?video=" + video).then(function (s) {
      if (s.job) { watchJob(s.job, function (j) { if (j.state === "done") { loadOverview(); suggest(); } }); return; }
      if (s.episode === null) { notice(s.reason); return; }
      state.suggested = s.episode;
      notice("Next seed to label: episode " + s.episode + " (" + s.reason +
        (s.with_video ? "; among episodes with video" : "") + ")",
        [["open episode " + s.episode, function () { notice(""); go("#/episode/" + s.episode); }]]);
      if (state.view === "overview") { scrollToEpisode(s.episode); renderRows(true); }
    }).catch(function (e) { notice("suggest: " + e.message); });
  }
  function refreshAll() {
    loadOverview().then(function () {
      if (state.view === "episode" && state.ep) openEpisode(state.ep.ep, true);
    });
  }

  // -- overview --------------------------------------------------------------------------------------
  function loadOverview() {
    return api("/api/overview").then(function (ov) {
      state.overview = ov;
      stats.overviewLoads += 1;
      $("dataset").textContent = ov.name + " · " + ov.episodes.length + " episodes";
      $("dataset").title = ov.dataset + "\nlabels: " + ov.labels_dir + "\npropagated: " + (ov.propagated_source || "none yet");
      var s = $("seeds");
      s.textContent = ov.seeds.length ? "seeds:" : "no seed yet";
      ov.seeds.forEach(function (e) { s.appendChild(el("span", "seed", String(e))); });
      s.title = ov.seed_source ? "from " + ov.seed_source + (ov.seed_is_person ? " (a person's)" : " (the pipeline's seed_labels stage)") : "";
      state.maxLen = ov.episodes.reduce(function (m, r) { return Math.max(m, r.length); }, 1);
      applyFilters();
    });
  }
  function parseEpisodes(spec) {
    spec = spec.trim();
    if (!spec) return null;
    var set = {};
    spec.split(",").forEach(function (part) {
      var m = part.trim().match(/^(\d+)(?:\s*-\s*(\d+))?$/);
      if (!m) return;
      var a = +m[1], b = m[2] === undefined ? a : +m[2];
      for (var i = a; i <= b; i++) set[i] = true;
    });
    return set;
  }
  function applyFilters() {
    var ov = state.overview;
    if (!ov) return;
    var eps = parseEpisodes($("f-episodes").value);
    var pmin = parseFloat($("f-pmin").value), pmax = parseFloat($("f-pmax").value);
    var cmin = parseFloat($("f-cost").value), video = $("f-video").checked;
    var rows = ov.episodes.filter(function (r) {
      if (eps && !eps[r.ep]) return false;
      if (video && !r.video) return false;
      if (!isNaN(pmin) && !(r.precision !== null && r.precision >= pmin)) return false;
      if (!isNaN(pmax) && !(r.precision !== null && r.precision <= pmax)) return false;
      if (!isNaN(cmin) && !(r.cost_pct !== null && r.cost_pct >= cmin)) return false;
      return true;
    });
    var key = $("f-sort").value;
    var num = function (v, dflt) { return v === null || v === undefined ? dflt : v; };
    var cmp = {
      cost: function (a, b) { return num(b.cost_pct, -1) - num(a.cost_pct, -1) || num(b.cost, -1) - num(a.cost, -1) || a.ep - b.ep; },
      ep: function (a, b) { return a.ep - b.ep; },
      speedup: function (a, b) { return num(a.speedup, 1e9) - num(b.speedup, 1e9) || a.ep - b.ep; },
      precision: function (a, b) { return num(b.precision, -1) - num(a.precision, -1) || a.ep - b.ep; },
      length: function (a, b) { return b.length - a.length || a.ep - b.ep; },
    }[key];
    rows.sort(cmp);
    state.order = rows;
    $("f-count").textContent = "showing " + rows.length + " of " + ov.episodes.length +
      (ov.costs_ready || !ov.seeds.length ? "" : " · scoring costs…");
    $("ov-spacer").style.height = rows.length * ROW_H + "px";
    renderRows(true);
  }
  var pool = [];
  var rendered = {};
  function makeRow() {
    var r = el("div", "ov-row");
    r.innerHTML = '<span class="c-ep"></span><span class="c-len"></span><span class="c-vid"></span>' +
      '<span class="c-cost"></span><span class="c-spd"></span><span class="c-prec"></span><span class="c-tl"><canvas></canvas></span>';
    r.onclick = function () { go("#/episode/" + r.dataset.ep); };
    return r;
  }
  function fillRow(r, row, top, width) {
    r.style.top = top + "px";
    r.dataset.ep = row.ep;
    r.className = "ov-row" + (state.suggested === row.ep ? " suggested" : "");
    var c = r.children;
    var tags = "";
    if (row.seed) tags += '<span class="tag">seed</span>';
    if (row.reviewed) tags += '<span class="tag rev">reviewed</span>';
    c[0].innerHTML = "<b>" + row.ep + "</b>" + tags;
    c[1].textContent = row.length;
    c[2].textContent = row.video ? "●" : "";
    c[2].title = row.video ? "video on disk" : "no video";
    c[3].textContent = row.seed ? "seed" : costText(row.cost_pct);
    c[3].title = row.best_seed === null ? "" : "alignment cost " + fmt(row.cost, 4) + " to seed " + row.best_seed +
      (row.cost_pct === null ? "" : "; worse than " + Math.round(row.cost_pct) + "% of the other episodes");
    c[4].textContent = row.speedup === null ? "–" : fmt(row.speedup, 2) + "×";
    c[5].textContent = row.precision === null ? "–" : Math.round(row.precision * 100) + "%";
    T.drawEpisodeStrips(c[6].firstChild, row, { width: width, height: 34, frames: state.maxLen });
  }
  var rafPending = false;
  function renderRows(force) {
    if (state.view !== "overview") return;
    if (!force) {
      if (rafPending) return;
      rafPending = true;
      requestAnimationFrame(function () { rafPending = false; renderRows(true); });
      return;
    }
    var sc = $("ov-scroll"), spacer = $("ov-spacer");
    var first = Math.max(0, Math.floor(sc.scrollTop / ROW_H) - 5);
    var last = Math.min(state.order.length, Math.ceil((sc.scrollTop + sc.clientHeight) / ROW_H) + 5);
    var width = Math.max(200, sc.clientWidth - 90 - 60 - 46 - 80 - 74 - 76 - 24 - 16);
    var keep = {};
    for (var i = first; i < last; i++) keep[i] = true;
    Object.keys(rendered).forEach(function (k) {
      if (!keep[k]) { pool.push(rendered[k]); rendered[k].remove(); delete rendered[k]; }
    });
    for (var j = first; j < last; j++) {
      var r = rendered[j] || pool.pop() || makeRow();
      fillRow(r, state.order[j], j * ROW_H, width);
      if (!rendered[j]) { spacer.appendChild(r); rendered[j] = r; }
    }
    if (stats.firstRender === null && state.order.length) {
      requestAnimationFrame(function () { if (stats.firstRender === null) stats.firstRender = performance.now(); });
    }
  }
  function scrollToEpisode(ep) {
    var i = state.order.findIndex(function (r) { return r.ep === ep; });
    if (i >= 0) $("ov-scroll").scrollTop = Math.max(0, i * ROW_H - 3 * ROW_H);
  }

  // -- episode: label editing ------------------------------------------------------------------------
  function toSegs(runs) {
    var out = [];
    for (var i = 0; i + 2 < runs.length; i += 3) out.push({ start: runs[i], end: runs[i + 1], label: LABELS[runs[i + 2]] });
    return out;
  }
  function toRuns(segs) {
    var out = [];
    segs.forEach(function (s) { out.push(s.start, s.end, LABELS.indexOf(s.label)); });
    return out;
  }
  function segAt(f) {
    var s = state.edit;
    for (var i = 0; i < s.length; i++) if (f >= s[i].start && f < s[i].end) return i;
    return s.length - 1;
  }
  function change(fn) {
    var before = JSON.stringify(state.edit);
    fn();
    if (JSON.stringify(state.edit) === before) return;
    state.history.push(before);
    if (state.history.length > 500) state.history.shift();
    state.future = [];
    setDirty(true);
    drawTimeline();
  }
  function setDirty(d) { state.dirty = d; $("ep-dirty").hidden = !d; }
  function mergeAround(i) {
    var s = state.edit;
    if (i + 1 < s.length && s[i + 1].label === s[i].label) { s[i].end = s[i + 1].end; s.splice(i + 1, 1); }
    if (i > 0 && s[i - 1].label === s[i].label) { s[i - 1].end = s[i].end; s.splice(i, 1); }
  }
  function labelFromCursor(label) {
    change(function () {
      var s = state.edit, f = state.cursor, i = segAt(f), seg = s[i];
      if (f > seg.start) {
        if (seg.label === label) return;
        s.splice(i + 1, 0, { start: f, end: seg.end, label: label });
        seg.end = f;
        i += 1;
      } else {
        seg.label = label;
      }
      mergeAround(i);
    });
  }
  function splitAt(f) {
    change(function () {
      var s = state.edit, i = segAt(f), seg = s[i];
      if (f <= seg.start || f >= seg.end) return;
      s.splice(i + 1, 0, { start: f, end: seg.end, label: seg.label });
      seg.end = f;
    });
  }
  function nearestBoundary(f) {
    var s = state.edit, best = -1, dist = Infinity;
    for (var i = 0; i + 1 < s.length; i++) {
      var d = Math.abs(s[i].end - f);
      if (d < dist) { dist = d; best = i; }
    }
    return best;
  }
  function mergeBoundary(k) {
    if (k < 0) return;
    change(function () {
      var s = state.edit, keep = segAt(state.cursor);
      var label = keep === k || keep === k + 1 ? s[keep].label : s[k].label;
      s[k] = { start: s[k].start, end: s[k + 1].end, label: label };
      s.splice(k + 1, 1);
      mergeAround(k);
    });
  }
  function flip() {
    change(function () {
      var i = segAt(state.cursor);
      state.edit[i].label = state.edit[i].label === "casual" ? "precision" : "casual";
      mergeAround(i);
    });
  }
  function undo() {
    if (!state.history.length) return;
    state.future.push(JSON.stringify(state.edit));
    state.edit = JSON.parse(state.history.pop());
    setDirty(true);
    drawTimeline();
  }
  function redo() {
    if (!state.future.length) return;
    state.history.push(JSON.stringify(state.edit));
    state.edit = JSON.parse(state.future.pop());
    setDirty(true);
    drawTimeline();
  }
  function startFrom(kind) {
    var ep = state.ep;
    var runs = kind === "blank" ? [0, ep.length, 0] : ep[kind];
    if (!runs) return;
    change(function () { state.edit = toSegs(runs); });
  }
  function save(mode) {
    var ep = state.ep;
    var body = { mode: mode, segments: mode === "remove_seed" ? undefined : state.edit };
    $("save-msg").textContent = "saving…";
    return api("/api/labels/" + ep.ep, body).then(function (r) {
      $("save-msg").textContent = {
        seed: "saved as the seed labels table", add_seed: "added to the seeds", reviewed: "saved as reviewed",
        remove_seed: "removed from the seeds",
      }[mode] + " → " + r.saved + " (seeds: " + r.seeds.join(", ") + ")" +
        (r.dvc_yaml === "updated" ? "; dvc.yaml updated (commit it)" : "");
      if (mode !== "remove_seed") setDirty(false);
      return loadOverview().then(function () { return openEpisode(ep.ep, true); });
    }).catch(function (e) { $("save-msg").textContent = "not saved: " + e.message; });
  }

  // -- episode: frames -------------------------------------------------------------------------------
  // Frames of one episode camera. A store asks only for frames of its own episode, while that episode is
  // open: closing it (another episode, the overview, leaving the page) aborts what is in flight, and a
  // frame the server refuses stops the store instead of being asked for again and again.
  function FrameStore(ep, cam, length) {
    this.ep = ep; this.cam = cam; this.length = length; this.blobs = {}; this.bitmaps = {}; this.order = [];
    this.inflight = 0; this.pending = {}; this.waiters = {};
    this.closed = false; this.failed = null; this.abort = new AbortController();
  }
  FrameStore.prototype.close = function () {
    if (this.closed) return;
    this.closed = true;
    this.abort.abort();
    var self = this;
    Object.keys(self.bitmaps).forEach(function (k) { self.bitmaps[k].close(); });
    self.bitmaps = {};
  };
  FrameStore.prototype.live = function () {
    return !this.closed && this.failed === null && state.ep !== null && state.ep.ep === this.ep;
  };
  function closeFrameStores() { cams.forEach(function (c) { c.store.close(); }); }
  FrameStore.prototype.url = function (i) { return "/api/frame/" + this.ep + "/" + this.cam + "/" + i + ".jpg"; };
  FrameStore.prototype.fetch = function (i) {
    var self = this;
    if (self.blobs[i] || self.pending[i] || !self.live() || !(i >= 0 && i < self.length)) return;
    self.pending[i] = true;
    self.inflight += 1;
    fetch(self.url(i), { signal: self.abort.signal }).then(function (r) {
      if (!r.ok) {
        self.failed = "frame " + i + ": HTTP " + r.status;
        if (r.status === 401) signedOut();
        throw new Error(self.failed);
      }
      return r.blob();
    }).then(function (b) {
      self.blobs[i] = b;
      var w = self.waiters[i];
      delete self.waiters[i];
      if (w) w.forEach(function (fn) { fn(); });
    }).catch(function () {}).then(function () {
      self.inflight -= 1;
      delete self.pending[i];
      self.pump();
    });
  };
  FrameStore.prototype.pump = function () {
    if (!this.live()) return;
    var n = this.length, c = state.cursor;
    var candidates = [];
    for (var d = 0; d < 90 && candidates.length < 8; d++) {
      var a = c + d, b = c - d;
      if (a < n && !this.blobs[a] && !this.pending[a]) candidates.push(a);
      if (d > 0 && d < 30 && b >= 0 && !this.blobs[b] && !this.pending[b]) candidates.push(b);
    }
    if (!candidates.length) {
      for (var k = 0; k < n && candidates.length < 8; k++) if (!this.blobs[k] && !this.pending[k]) candidates.push(k);
    }
    for (var j = 0; j < candidates.length && this.inflight < 6; j++) this.fetch(candidates[j]);
  };
  FrameStore.prototype.bitmap = function (i) {
    var self = this;
    if (self.bitmaps[i]) return Promise.resolve(self.bitmaps[i]);
    var got = self.blobs[i] ? Promise.resolve() : new Promise(function (res) {
      (self.waiters[i] = self.waiters[i] || []).push(res);
      self.fetch(i);
    });
    return got.then(function () { return createImageBitmap(self.blobs[i]); }).then(function (bm) {
      if (self.bitmaps[i]) { bm.close(); return self.bitmaps[i]; }
      self.bitmaps[i] = bm;
      self.order.push(i);
      while (self.order.length > 48) {
        var old = self.order.shift();
        if (self.bitmaps[old] && Math.abs(old - state.cursor) > 3) { self.bitmaps[old].close(); delete self.bitmaps[old]; }
      }
      return bm;
    });
  };
  var cams = [];
  function drawCamera(cam, bm) {
    var cv = cam.canvas, ctx = cv.getContext("2d");
    if (cv.width !== bm.width) { cv.width = bm.width; cv.height = bm.height; }
    ctx.drawImage(bm, 0, 0);
    cam.shown = state.cursor;
    // keyframe boxes at this frame
    state.keyframes.forEach(function (k) {
      if (k.frame !== state.cursor || !k.box || (k.camera && k.camera !== cam.key)) return;
      ctx.strokeStyle = "#ffde00"; ctx.lineWidth = 3;
      ctx.strokeRect(k.box[0], k.box[1], k.box[2] - k.box[0], k.box[3] - k.box[1]);
      ctx.fillStyle = "#ffde00"; ctx.font = "bold 16px sans-serif";
      ctx.fillText(k.entity, k.box[0] + 3, Math.max(16, k.box[1] - 4));
    });
    if (cam.drag) {
      var d = cam.drag;
      ctx.strokeStyle = "#00e5ff"; ctx.lineWidth = 2; ctx.setLineDash([6, 4]);
      ctx.strokeRect(Math.min(d.x0, d.x1), Math.min(d.y0, d.y1), Math.abs(d.x1 - d.x0), Math.abs(d.y1 - d.y0));
      ctx.setLineDash([]);
    }
  }
  function showFrame(stepStart) {
    var f = state.cursor;
    $("frame-label").textContent = "frame " + f + " / " + (state.ep.length - 1) + "  (" + (f / state.ep.fps).toFixed(2) + " s)";
    drawTimeline();
    var pending = cams.length;
    if (!pending && stepStart !== undefined) recordStep(stepStart, f);
    cams.forEach(function (cam) {
      var sync = cam.store.bitmaps[f];
      var done = function (bm) {
        if (state.cursor !== f) return;
        drawCamera(cam, bm);
        pending -= 1;
        if (pending === 0 && stepStart !== undefined) recordStep(stepStart, f);
      };
      if (sync) done(sync);
      else cam.store.bitmap(f).then(done);
      cam.store.pump();
      // decode the next few frames ahead so stepping and playing draw synchronously
      for (var a = 1; a <= 3; a++) if (f + a < state.ep.length && cam.store.blobs[f + a]) cam.store.bitmap(f + a);
      if (f > 0 && cam.store.blobs[f - 1]) cam.store.bitmap(f - 1);
    });
  }
  function recordStep(t0, f) {
    requestAnimationFrame(function () {
      stats.steps.push({ frame: f, ms: performance.now() - t0 });
      if (stats.steps.length > 2000) stats.steps.shift();
    });
  }
  function seek(f, stepStart) {
    if (!state.ep) return;
    state.cursor = Math.max(0, Math.min(state.ep.length - 1, Math.round(f)));
    showFrame(stepStart);
  }
  var playTimer = null;
  function togglePlay() {
    state.playing = !state.playing;
    $("btn-play").textContent = state.playing ? "❚❚" : "▶";
    if (!state.playing) return;
    var t0 = performance.now(), f0 = state.cursor;
    if (f0 >= state.ep.length - 1) f0 = 0;
    (function tick() {
      if (!state.playing || !state.ep) return;
      var f = f0 + Math.floor(((performance.now() - t0) / 1000) * state.ep.fps);
      if (f >= state.ep.length) { seek(state.ep.length - 1); togglePlay(); return; }
      if (f !== state.cursor) seek(f);
      playTimer = requestAnimationFrame(tick);
    })();
  }

  // -- episode: timeline canvas ----------------------------------------------------------------------
  var LEFT = 118, EDIT_H = 26;
  function layout() {
    var ep = state.ep, rows = [];
    var y = 6;
    rows.push({ kind: "edit", name: "edit (your labels)", y: y, h: EDIT_H }); y += EDIT_H + 6;
    [["reviewed", "reviewed"], ["seed", "seed"], ["truth", "ground truth"], ["prop", "propagated"], ["compiled", "compiled"]].forEach(function (k) {
      if (ep[k[0]]) { rows.push({ kind: "strip", key: k[0], name: k[1], y: y, h: 12 }); y += k[0] === "prop" ? 19 : 16; }
      if (k[0] === "prop" && ep.prop && ep.confidence) {
        y += 2;
        rows.push({ kind: "confidence", name: "confidence", y: y, h: T.CONFIDENCE_H }); y += T.CONFIDENCE_H + 18;
      }
    });
    ep.signals.forEach(function (s) { rows.push({ kind: "signal", sig: s, name: s.name, y: y + 4, h: 40 }); y += 48; });
    return { rows: rows, height: y + 16 };
  }
  function frameAtX(x) {
    var w = state.tlWidth - LEFT - 10;
    return Math.max(0, Math.min(state.ep.length - 1, Math.floor(((x - LEFT) / w) * state.ep.length)));
  }
  function xAtFrame(f) { return LEFT + (f / state.ep.length) * (state.tlWidth - LEFT - 10); }
  function drawTimeline() {
    var ep = state.ep;
    if (!ep) return;
    var cv = $("timeline");
    var L = layout();
    state.tlLayout = L;
    state.tlWidth = cv.parentNode.clientWidth - 24;
    var ctx = T.setupCanvas(cv, state.tlWidth, L.height);
    document.documentElement.style.setProperty("--tl-h", L.height + "px");
    var w = state.tlWidth - LEFT - 10;
    ctx.clearRect(0, 0, state.tlWidth, L.height);
    ctx.font = "12px system-ui, sans-serif";
    ctx.textBaseline = "middle";
    L.rows.forEach(function (r) {
      ctx.fillStyle = "#444";
      ctx.fillText(r.name, 6, r.y + r.h / 2);
      var box = { x: LEFT, y: r.y, w: w, h: r.h, frames: ep.length };
      if (r.kind === "edit") {
        T.drawRuns(ctx, toRuns(state.edit), box);
        ctx.fillStyle = "#000";
        state.edit.forEach(function (s, i) {
          if (i === 0) return;
          var x = Math.round(T.xOf(s.start, box));
          ctx.fillRect(x - 1.5, r.y - 3, 3, r.h + 6);
        });
        ctx.strokeStyle = "#333"; ctx.strokeRect(LEFT - 0.5, r.y - 0.5, w + 1, r.h + 1);
      } else if (r.kind === "confidence") {
        T.drawConfidence(ctx, ep.confidence, box, ep.confidence_mean);
      } else if (r.kind === "strip") {
        T.drawRuns(ctx, ep[r.key], box);
        if (r.key === "prop" && ep.forced) T.drawSpans(ctx, ep.forced, { x: LEFT, y: r.y + r.h + 1, w: w, h: 3, frames: ep.length });
      } else {
        drawSignal(ctx, r.sig, box);
      }
    });
    // axis ticks
    ctx.fillStyle = "#888"; ctx.textBaseline = "top";
    var step = niceStep(ep.length / 10);
    for (var f = 0; f < ep.length; f += step) {
      var x = xAtFrame(f);
      ctx.fillRect(x, L.height - 15, 1, 3);
      ctx.fillText(String(f), x - (f ? 8 : 0), L.height - 12);
    }
    // cursor
    var cx = xAtFrame(state.cursor + 0.5);
    ctx.fillStyle = "rgba(220,0,0,0.85)";
    ctx.fillRect(cx - 0.75, 0, 1.5, L.height - 14);
  }
  function niceStep(x) {
    var p = Math.pow(10, Math.floor(Math.log10(Math.max(x, 1))));
    var m = x / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }
  function drawSignal(ctx, sig, box) {
    var v = sig.values, lo = Infinity, hi = -Infinity;
    v.forEach(function (a) { if (a !== null) { if (a < lo) lo = a; if (a > hi) hi = a; } });
    if (sig.kind === "gripper") { lo = Math.min(lo, 0); hi = Math.max(hi, 1); }
    ctx.fillStyle = "#fbfbfb"; ctx.fillRect(box.x, box.y, box.w, box.h);
    ctx.strokeStyle = "#e4e4e4"; ctx.strokeRect(box.x + 0.5, box.y + 0.5, box.w - 1, box.h - 1);
    if (!(hi > lo)) { hi = lo + 1; }
    ctx.strokeStyle = sig.kind === "gripper" ? "#31a354" : sig.kind === "speed" ? "#756bb1" : "#3182bd";
    ctx.lineWidth = 1.2;
    ctx.beginPath();
    var pen = false;
    for (var i = 0; i < v.length; i++) {
      if (v[i] === null) { pen = false; continue; }
      var x = T.xOf(i + 0.5, box), y = box.y + box.h - 2 - ((v[i] - lo) / (hi - lo)) * (box.h - 4);
      if (pen) ctx.lineTo(x, y); else ctx.moveTo(x, y);
      pen = true;
    }
    ctx.stroke();
    ctx.fillStyle = "#999"; ctx.font = "10px system-ui, sans-serif"; ctx.textBaseline = "top";
    ctx.fillText(hi.toPrecision(3), box.x + box.w - 34, box.y + 1);
    ctx.font = "12px system-ui, sans-serif"; ctx.textBaseline = "middle";
  }
  var drag = null;
  function boundaryNearX(x) {
    if (!state.edit) return -1;
    for (var i = 0; i + 1 < state.edit.length; i++) {
      if (Math.abs(xAtFrame(state.edit[i].end) - x) <= 5) return i;
    }
    return -1;
  }
  function inEdit(y) {
    var r = state.tlLayout.rows[0];
    return y >= r.y - 4 && y <= r.y + r.h + 4;
  }
  function pos(ev) {
    var rect = $("timeline").getBoundingClientRect();
    return { x: ev.clientX - rect.left, y: ev.clientY - rect.top };
  }
  function bindTimeline() {
    var cv = $("timeline");
    cv.addEventListener("mousedown", function (ev) {
      if (!state.ep) return;
      var p = pos(ev);
      cv.focus();
      var k = inEdit(p.y) ? boundaryNearX(p.x) : -1;
      if (k >= 0) {
        drag = { kind: "boundary", k: k, before: JSON.stringify(state.edit) };
      } else if (p.x >= LEFT) {
        drag = { kind: "scrub" };
        seek(frameAtX(p.x));
      }
      ev.preventDefault();
    });
    window.addEventListener("mousemove", function (ev) {
      var p = pos(ev);
      if (!drag) {
        if (state.ep && ev.target === cv) cv.style.cursor = inEdit(p.y) && boundaryNearX(p.x) >= 0 ? "col-resize" : "default";
        return;
      }
      if (drag.kind === "scrub") { seek(frameAtX(p.x)); return; }
      var s = state.edit, k = drag.k;
      var f = Math.round(((p.x - LEFT) / (state.tlWidth - LEFT - 10)) * state.ep.length);
      f = Math.max(s[k].start + 1, Math.min(s[k + 1].end - 1, f));
      if (f !== s[k].end) { s[k].end = f; s[k + 1].start = f; drawTimeline(); }
    });
    window.addEventListener("mouseup", function () {
      if (drag && drag.kind === "boundary") {
        if (JSON.stringify(state.edit) !== drag.before) {
          state.history.push(drag.before);
          state.future = [];
          setDirty(true);
        }
      }
      drag = null;
    });
    cv.addEventListener("dblclick", function (ev) {
      if (!state.ep) return;
      var p = pos(ev);
      if (!inEdit(p.y)) return;
      var k = boundaryNearX(p.x);
      if (k >= 0) mergeBoundary(k);
      else splitAt(frameAtX(p.x));
    });
    window.addEventListener("resize", function () { if (state.view === "episode") drawTimeline(); else renderRows(); });
  }

  // -- episode: keyframes ----------------------------------------------------------------------------
  function loadKeyframes() {
    return api("/api/keyframes?episode=" + state.ep.ep).then(function (k) {
      state.keyframes = k.keyframes;
      state.entities = k.entities;
      state.kfFile = k.file;
      var sel = $("kf-entity"), cur = sel.value;
      sel.innerHTML = "";
      k.entities.forEach(function (e) { var o = el("option", "", e); o.value = e; sel.appendChild(o); });
      if (cur && k.entities.indexOf(cur) >= 0) sel.value = cur;
      $("kf-file").textContent = "file: " + k.file + " · entities: " + k.entities_from;
      $("btn-box").disabled = !k.entities.length;
      var ul = $("kf-list");
      ul.innerHTML = "";
      k.keyframes.forEach(function (r) {
        var li = el("li");
        var a = el("a", "", "frame " + r.frame + " · " + r.entity + (r.box ? " [" + r.box.map(Math.round).join(", ") + "]" : " (points)"));
        a.onclick = function () { seek(r.frame); };
        var del = el("button", "small", "×");
        del.title = "delete this keyframe";
        del.onclick = function () {
          api("/api/keyframes/delete", { episode: r.episode, frame: r.frame, entity: r.entity, camera: r.camera || null })
            .then(function () { loadKeyframes().then(function () { showFrame(); }); })
            .catch(function (e) { notice("keyframe: " + e.message); });
        };
        li.appendChild(a); li.appendChild(document.createTextNode(" ")); li.appendChild(del);
        ul.appendChild(li);
      });
    });
  }
  function toggleBox() {
    if (state.tool !== "box" && !state.entities.length) {
      notice("No entities to draw boxes for: set tracks.entities in params.yaml.");
      return;
    }
    state.tool = state.tool === "box" ? null : "box";
    $("btn-box").classList.toggle("active", state.tool === "box");
    cams.forEach(function (c) { c.canvas.classList.toggle("boxing", state.tool === "box"); });
  }
  function bindCamera(cam) {
    var cv = cam.canvas;
    var toImg = function (ev) {
      var r = cv.getBoundingClientRect();
      return { x: ((ev.clientX - r.left) / r.width) * cv.width, y: ((ev.clientY - r.top) / r.height) * cv.height };
    };
    cv.addEventListener("mousedown", function (ev) {
      if (state.tool !== "box") return;
      var p = toImg(ev);
      cam.drag = { x0: p.x, y0: p.y, x1: p.x, y1: p.y };
      ev.preventDefault();
    });
    cv.addEventListener("mousemove", function (ev) {
      if (!cam.drag) return;
      var p = toImg(ev);
      cam.drag.x1 = p.x; cam.drag.y1 = p.y;
      var bm = cam.store.bitmaps[state.cursor];
      if (bm) drawCamera(cam, bm);
    });
    cv.addEventListener("mouseup", function () {
      var d = cam.drag;
      cam.drag = null;
      if (!d) return;
      var box = [Math.min(d.x0, d.x1), Math.min(d.y0, d.y1), Math.max(d.x0, d.x1), Math.max(d.y0, d.y1)];
      if (box[2] - box[0] < 3 || box[3] - box[1] < 3) { showFrame(); return; }
      var entity = $("kf-entity").value;
      api("/api/keyframes", { episode: state.ep.ep, frame: state.cursor, entity: entity, camera: cam.key, box: box })
        .then(function () { return loadKeyframes(); })
        .then(function () { showFrame(); toggleBox(); })
        .catch(function (e) { notice("keyframe not saved: " + e.message); showFrame(); });
    });
  }

  // -- episode: open ---------------------------------------------------------------------------------
  function openEpisode(epIndex, keepEdits) {
    return api("/api/episode/" + epIndex).then(function (ep) {
      var wanted = location.hash.match(/^#\/episode\/(\d+)/);
      if (!wanted || +wanted[1] !== ep.ep) return;  // the person has moved on while it loaded
      var same = state.ep && state.ep.ep === ep.ep;
      var oldEdit = state.edit;
      state.ep = ep;
      if (!same) { state.cursor = 0; state.history = []; state.future = []; $("save-msg").textContent = ""; }
      if (same && keepEdits && oldEdit && state.dirty) {
        state.edit = oldEdit;
      } else {
        var start = ep.reviewed || ep.seed || ep.prop || ep.truth || [0, ep.length, 0];
        state.edit = toSegs(start);
        setDirty(false);
      }
      $("ep-title").textContent = "episode " + ep.ep;
      var info = ep.length + " frames at " + ep.fps + " fps";
      if (ep.is_seed) info += " · a seed";
      else if (ep.cost !== null) {
        info += " · alignment to seed " + ep.best_seed + ": " + (ep.cost_pct === null ? "" : "percentile " +
          Math.round(ep.cost_pct) + " of the episodes (100 = worst covered), ") + "cost " + ep.cost.toFixed(4);
      }
      if (ep.tasks.length) info += " · " + ep.tasks[0];
      $("ep-info").textContent = info;
      var cf = ep.compiled_factors || {};
      $("tl-legend").hidden = !ep.compiled;
      $("tl-legend-contact").textContent = cf.contact === undefined
        ? "no contact frames (compile.contact_factor off)"
        : "contact: kept at factor " + cf.contact + " inside precision (compile.contact_factor)";
      $("tl-legend-factors").textContent = ep.compiled
        ? "compiled strip: what compile wrote (replicas.parquet), factors casual " + cf.casual + ", precision " + cf.precision
        : "";
      $("btn-remove-seed").disabled = !ep.is_seed;
      var sel = $("start-from");
      sel.innerHTML = "";
      [["", "…"], ["reviewed", "reviewed"], ["seed", "seed"], ["prop", "propagated"], ["truth", "ground truth"], ["blank", "all casual"]]
        .forEach(function (k) {
          if (k[0] && k[0] !== "blank" && !ep[k[0]]) return;
          var o = el("option", "", k[1]); o.value = k[0]; sel.appendChild(o);
        });
      if (!same) {
        var box = $("cameras");
        box.innerHTML = "";
        closeFrameStores();
        cams = [];
        ep.cameras.forEach(function (c) {
          var d = el("div", c.video ? "cam" : "cam novideo");
          d.appendChild(el("div", "cam-name", c.key));
          if (!c.video) { d.appendChild(el("div", "", "no video on disk for this episode")); box.appendChild(d); return; }
          var cv = el("canvas");
          cv.width = 640; cv.height = 480;
          d.appendChild(cv);
          box.appendChild(d);
          var cam = { key: c.key, index: c.index, canvas: cv, store: new FrameStore(ep.ep, c.index, ep.length) };
          bindCamera(cam);
          cams.push(cam);
        });
        if (!ep.cameras.length || !cams.length) box.appendChild(el("div", "cam novideo", ep.cameras.length ? "" : "this dataset has no cameras: the signals alone"));
        cams.forEach(function (cam) { cam.store.pump(); });
      }
      return loadKeyframes().then(function () { showFrame(); });
    }).catch(function (e) { notice("episode " + epIndex + ": " + e.message); });
  }
  function neighbour(delta) {
    if (!state.order.length || !state.ep) return;
    var i = state.order.findIndex(function (r) { return r.ep === state.ep.ep; });
    var j = Math.max(0, Math.min(state.order.length - 1, i + delta));
    if (j !== i) go("#/episode/" + state.order[j].ep);
  }

  // -- routing and keys ------------------------------------------------------------------------------
  function go(hash) {
    if (state.view === "episode" && state.dirty && !hash.startsWith("#/episode/" + (state.ep && state.ep.ep)) &&
        !confirm("Unsaved label changes on episode " + state.ep.ep + ". Leave anyway?")) return;
    location.hash = hash;
  }
  function route() {
    var m = location.hash.match(/^#\/episode\/(\d+)/);
    if (state.playing) togglePlay();
    if (m) {
      state.view = "episode";
      $("overview").hidden = true;
      $("episode").hidden = false;
      if (state.ep && state.ep.ep !== +m[1]) setDirty(false);
      openEpisode(+m[1]);
    } else {
      state.view = "overview";
      $("episode").hidden = true;
      $("overview").hidden = false;
      state.ep = null;
      closeFrameStores();
      cams = [];
      renderRows(true);
    }
  }
  function onKey(ev) {
    var tag = (ev.target.tagName || "").toLowerCase();
    if (tag === "input" || tag === "select" || tag === "textarea") return;
    var k = ev.key, mod = ev.ctrlKey || ev.metaKey;
    if (k === "P" && ev.shiftKey && !mod) { propagate(); ev.preventDefault(); return; }
    if (state.view !== "episode" || !state.ep) return;
    var t0 = performance.now();
    if (mod && (k === "z" || k === "Z")) { if (ev.shiftKey) redo(); else undo(); ev.preventDefault(); return; }
    if (mod && (k === "y" || k === "Y")) { redo(); ev.preventDefault(); return; }
    if (mod) return;
    switch (k) {
      case " ": togglePlay(); break;
      case "ArrowRight": seek(state.cursor + (ev.shiftKey ? 10 : 1), t0); break;
      case "ArrowLeft": seek(state.cursor - (ev.shiftKey ? 10 : 1), t0); break;
      case "Home": seek(0, t0); break;
      case "End": seek(state.ep.length - 1, t0); break;
      case "c": labelFromCursor("casual"); break;
      case "p": labelFromCursor("precision"); break;
      case "s": splitAt(state.cursor); break;
      case "m": mergeBoundary(nearestBoundary(state.cursor)); break;
      case "t": flip(); break;
      case "b": toggleBox(); break;
      case "[": neighbour(-1); break;
      case "]": neighbour(1); break;
      case "Escape": if (state.tool) toggleBox(); else go("#/"); break;
      default: return;
    }
    ev.preventDefault();
  }

  function init() {
    $("btn-propagate").onclick = propagate;
    $("btn-suggest").onclick = suggest;
    ["f-episodes", "f-pmin", "f-pmax", "f-cost"].forEach(function (id) {
      $(id).addEventListener("input", applyFilters);
      $(id).addEventListener("change", applyFilters);
    });
    ["f-sort", "f-video"].forEach(function (id) { $(id).addEventListener("change", applyFilters); });
    $("ov-scroll").addEventListener("scroll", function () { renderRows(); });
    $("btn-back").onclick = function () { go("#/"); };
    $("btn-prev").onclick = function () { neighbour(-1); };
    $("btn-next").onclick = function () { neighbour(1); };
    $("btn-play").onclick = togglePlay;
    $("btn-casual").onclick = function () { labelFromCursor("casual"); };
    $("btn-precision").onclick = function () { labelFromCursor("precision"); };
    $("btn-split").onclick = function () { splitAt(state.cursor); };
    $("btn-merge").onclick = function () { mergeBoundary(nearestBoundary(state.cursor)); };
    $("btn-toggle").onclick = flip;
    $("btn-undo").onclick = undo;
    $("btn-redo").onclick = redo;
    $("start-from").onchange = function (ev) { if (ev.target.value) startFrom(ev.target.value); ev.target.value = ""; };
    $("btn-save-seed").onclick = function () { save("seed"); };
    $("btn-add-seed").onclick = function () { save("add_seed"); };
    $("btn-save-reviewed").onclick = function () { save("reviewed"); };
    $("btn-remove-seed").onclick = function () { save("remove_seed"); };
    $("btn-box").onclick = toggleBox;
    document.addEventListener("keydown", onKey);
    window.addEventListener("hashchange", route);
    window.addEventListener("pagehide", closeFrameStores);
    window.addEventListener("beforeunload", function (ev) { if (state.dirty) { ev.preventDefault(); ev.returnValue = ""; } });
    bindTimeline();
    loadOverview().then(function () {
      route();
      if (state.overview.seeds.length && !state.overview.costs_ready) {
        api("/api/coverage", {}).then(function (job) { watchJob(job, function () { loadOverview(); }); });
      }
    }).catch(function (e) { notice("cannot load the overview: " + e.message); });
  }
  // for tests and benchmarks: the timeline's geometry in CSS pixels of the canvas
  window.__studio = {
    state: state,
    xAtFrame: function (f) { return xAtFrame(f); },
    editRow: function () { return state.tlLayout && state.tlLayout.rows[0]; },
    segments: function () { return state.edit && JSON.parse(JSON.stringify(state.edit)); },
    frameStores: function () { return cams.map(function (c) { return c.store; }); },
    seekTo: function (f) { seek(f); },
  };
  init();
})();
