/* Label timelines on a <canvas>: shared by the studio's pages and `espada report`.
 *
 * Segments travel as flat arrays [start, end, code, start, end, code, ...] (code 0 casual, 1 precision,
 * 2 contact: a precision frame compile kept at compile.contact_factor),
 * frame spans (gripper-forced frames) as [start, end, ...]; frames are half-open [start, end).
 *
 *   EspadaTimeline.drawRuns(ctx, runs, {x, y, w, h, frames})    one strip
 *   EspadaTimeline.drawSpans(ctx, spans, {x, y, w, h, frames})  black marks (forced frames)
 *   EspadaTimeline.drawEpisodeStrips(canvas, row, {frames})     the overview's three strips
 *   EspadaTimeline.drawConfidence(ctx, values, box, mean)       per-frame confidence strip + legend
 *   EspadaTimeline.setupCanvas(canvas, cssW, cssH)              sized for the device pixel ratio
 */
(function (root) {
  "use strict";
  var COLOURS = { casual: "#9ecae1", precision: "#e6550d", contact: "#67000d" };
  var CODE_COLOURS = [COLOURS.casual, COLOURS.precision, COLOURS.contact];
  var EMPTY = "#f0f0f0";

  function setupCanvas(canvas, cssW, cssH) {
    var dpr = root.devicePixelRatio || 1;
    var w = Math.max(1, Math.round(cssW * dpr)), h = Math.max(1, Math.round(cssH * dpr));
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
      canvas.style.width = cssW + "px";
      canvas.style.height = cssH + "px";
    }
    var ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return ctx;
  }

  function xOf(frame, box) {
    return box.x + (frame / box.frames) * box.w;
  }

  function drawRuns(ctx, runs, box) {
    if (!runs || !runs.length) {
      ctx.fillStyle = EMPTY;
      ctx.fillRect(box.x, box.y, box.w, box.h);
      return;
    }
    for (var i = 0; i + 2 < runs.length; i += 3) {
      var x0 = xOf(runs[i], box), x1 = xOf(runs[i + 1], box);
      ctx.fillStyle = CODE_COLOURS[runs[i + 2]] || "#999";
      ctx.fillRect(x0, box.y, Math.max(x1 - x0, 0.75), box.h);
    }
    if (box.boundaries !== false) {
      ctx.fillStyle = "rgba(0,0,0,0.55)";
      for (var k = 3; k + 2 < runs.length; k += 3) {
        ctx.fillRect(Math.round(xOf(runs[k], box)) - 0.5, box.y, 1, box.h);
      }
    }
  }

  function drawSpans(ctx, spans, box, colour) {
    if (!spans || !spans.length) return;
    ctx.fillStyle = colour || "#111";
    for (var i = 0; i + 1 < spans.length; i += 2) {
      var x0 = xOf(spans[i], box), x1 = xOf(spans[i + 1], box);
      ctx.fillRect(x0, box.y, Math.max(x1 - x0, 1), box.h);
    }
  }

  /* Per-frame confidence of propagated labels (0..1, null: none) as a strip shaded from dark (unsure)
   * to light (sure) with the value as a line over it, and under it a legend: the ramp from 0 to 1 and
   * the episode's mean. The legend takes the 16 px below the strip. */
  var CONFIDENCE_H = 14;
  function confidenceColour(c) {
    var lo = [117, 107, 177], hi = [242, 240, 247]; // purple (0) to near-white (1)
    var t = Math.max(0, Math.min(1, c));
    return "rgb(" + lo.map(function (a, i) { return Math.round(a + (hi[i] - a) * t); }).join(",") + ")";
  }
  function drawConfidence(ctx, values, box, mean) {
    if (!values || !values.length) return;
    var n = values.length, i;
    ctx.fillStyle = EMPTY;
    ctx.fillRect(box.x, box.y, box.w, box.h);
    for (i = 0; i < n; i++) {
      if (values[i] === null) continue;
      var x0 = xOf(i, box), x1 = xOf(i + 1, box);
      ctx.fillStyle = confidenceColour(values[i]);
      ctx.fillRect(x0, box.y, Math.max(x1 - x0, 0.75), box.h);
    }
    ctx.strokeStyle = "#111";
    ctx.lineWidth = 1;
    ctx.beginPath();
    var pen = false;
    for (i = 0; i < n; i++) {
      if (values[i] === null) { pen = false; continue; }
      var x = xOf(i + 0.5, box), y = box.y + box.h - 1 - Math.max(0, Math.min(1, values[i])) * (box.h - 2);
      if (pen) ctx.lineTo(x, y); else ctx.moveTo(x, y);
      pen = true;
    }
    ctx.stroke();
    ctx.strokeStyle = "rgba(0,0,0,0.25)";
    ctx.strokeRect(box.x - 0.5, box.y - 0.5, box.w + 1, box.h + 1);
    // legend: "confidence 0 [ramp] 1 (line: value; 1 = seed or gripper-forced) mean 0.83"
    var ly = box.y + box.h + 3, lx = box.x, rw = 60;
    ctx.save();
    ctx.font = "10px system-ui, sans-serif";
    ctx.textBaseline = "top";
    ctx.fillStyle = "#555";
    ctx.fillText("0", lx, ly);
    for (i = 0; i < rw; i++) {
      ctx.fillStyle = confidenceColour(i / (rw - 1));
      ctx.fillRect(lx + 9 + i, ly + 1, 1, 9);
    }
    ctx.strokeStyle = "rgba(0,0,0,0.3)";
    ctx.strokeRect(lx + 8.5, ly + 0.5, rw + 1, 10);
    ctx.fillStyle = "#555";
    ctx.fillText("1  confidence of the propagated label (line: the value; 1 on seeds and gripper-forced frames)" +
      (mean === null || mean === undefined ? "" : "  \u00b7  episode mean " + mean.toFixed(2)), lx + rw + 13, ly);
    ctx.restore();
  }

  /* The overview's row: a person's labels (or the seed's), ground truth, propagated labels with the
   * gripper-forced frames as black marks under them. `opts.frames` is the shared time scale. */
  function drawEpisodeStrips(canvas, row, opts) {
    var cssW = opts.width || canvas.clientWidth || 600, cssH = opts.height || 34;
    var ctx = setupCanvas(canvas, cssW, cssH);
    ctx.clearRect(0, 0, cssW, cssH);
    var frames = opts.frames || row.length;
    var w = Math.max(1, (cssW - 2) * (row.length / frames));
    var box = function (y, h) { return { x: 1, y: y, w: w, h: h, frames: row.length }; };
    var person = row.reviewed || row.seed;
    if (person) drawRuns(ctx, person, box(1, 7));
    if (row.truth) drawRuns(ctx, row.truth, box(10, 7));
    drawRuns(ctx, row.prop, box(19, 10));
    drawSpans(ctx, row.forced, box(30, 3));
    ctx.strokeStyle = "rgba(0,0,0,0.25)";
    ctx.strokeRect(0.5, 18.5, w + 1, 11);
    return ctx;
  }

  root.EspadaTimeline = {
    COLOURS: COLOURS,
    CODE_COLOURS: CODE_COLOURS,
    setupCanvas: setupCanvas,
    drawRuns: drawRuns,
    drawSpans: drawSpans,
    drawEpisodeStrips: drawEpisodeStrips,
    drawConfidence: drawConfidence,
    confidenceColour: confidenceColour,
    CONFIDENCE_H: CONFIDENCE_H,
    xOf: xOf,
  };
})(typeof window !== "undefined" ? window : this);
