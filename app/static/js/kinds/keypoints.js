/* keypoints: click each body part of one person in order; visible / occluded / not in the image.
   Keys: V visible, O occluded, N not in the image, [ ] previous / next part, + / - zoom, arrows pan,
   Z fit the person, 0 the whole photo. A press that moves less than DRAG_PX places the current part,
   even on top of a placed point (eyes beside the nose); a press on a point that moves further drags it.
   Wheel and pinch zoom, and a small person starts zoomed in; a magnifier follows the pointer. */
(function () {
  "use strict";
  var C = window.Crowdset;

  var COCO_NAMES = ["nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee",
    "left_ankle", "right_ankle"];
  var COCO_SKELETON = [[16, 14], [14, 12], [17, 15], [15, 13], [12, 13], [6, 12], [7, 13], [6, 7], [6, 8], [7, 9],
    [8, 10], [9, 11], [2, 3], [1, 2], [1, 3], [2, 4], [3, 5], [4, 6], [5, 7]];
  // COCO's colours: the person's left red, right green, the middle (nose) blue.
  var COLOURS = { left: "#ff3b3b", right: "#22c55e", middle: "#2f7bff" };

  var els = {};
  var payload = null, names = [], limbs = [], size = { width: 1, height: 1 }, radius = 6;
  var drag = null;
  var DRAG_PX = 6; // screen pixels a press must move before it drags a point instead of placing a part
  var view = null; // the part of the image shown: {x, y, w, h} in image pixels
  var touches = {}; // active touch pointers, for pinch
  var pinch = null;

  function side(name) { return /^left/.test(name) ? "left" : /^right/.test(name) ? "right" : "middle"; }
  /* A limb is the colour of its side; nose-to-eye limbs take the eye's side, a left-right limb is the middle's. */
  function limbSide(a, b) {
    if (a === b) return a;
    if (a === "middle") return b;
    if (b === "middle") return a;
    return "middle";
  }
  function pretty(name) {
    var s = String(name || "").replace(/_/g, " ").trim();
    return s ? s.charAt(0).toUpperCase() + s.slice(1) : s;
  }
  function clamp(v, lo, hi) { return Math.max(lo, Math.min(hi, v)); }

  function toImage(e) {
    var pt = els.scene.createSVGPoint();
    pt.x = e.clientX; pt.y = e.clientY;
    var m = els.scene.getScreenCTM();
    if (!m) return null;
    var p = pt.matrixTransform(m.inverse());
    return [Math.round(clamp(p.x, 0, size.width) * 10) / 10, Math.round(clamp(p.y, 0, size.height) * 10) / 10];
  }

  /* ---- zoom and pan: the scene's viewBox is the part of the image shown ---- */
  function setView(v) {
    var minW = Math.max(8, size.width / 40);
    var w = clamp(v.w, minW, size.width), h = w * size.height / size.width;
    var x = clamp(v.x, 0, size.width - w), y = clamp(v.y, 0, size.height - h);
    view = { x: x, y: y, w: w, h: h };
    els.scene.setAttribute("viewBox", [x, y, w, h].map(function (n) { return Math.round(n * 100) / 100; }).join(" "));
    els.scene.setAttribute("data-zoom", String(Math.round(size.width / w * 100) / 100));
    radius = Math.max(0.6, Math.max(w, h) * 0.008);
  }
  function zoomAt(factor, cx, cy) {
    var w = view.w / factor;
    var fx = (cx - view.x) / view.w, fy = (cy - view.y) / view.h;
    var h = w * size.height / size.width;
    setView({ x: cx - fx * w, y: cy - fy * h, w: w, h: h });
  }
  function zoomCentre(factor) { zoomAt(factor, view.x + view.w / 2, view.y + view.h / 2); }
  function pan(dx, dy) { setView({ x: view.x + dx * view.w, y: view.y + dy * view.h, w: view.w, h: view.h }); }
  /* The person's box with a margin, as large as the photo allows. */
  function fitPerson() {
    var b = payload && payload.bbox;
    if (!b) { setView({ x: 0, y: 0, w: size.width, h: size.height }); return; }
    var margin = 0.25;
    var w = Math.max(b[2] * (1 + 2 * margin), b[3] * (1 + 2 * margin) * size.width / size.height);
    var h = w * size.height / size.width;
    setView({ x: b[0] + b[2] / 2 - w / 2, y: b[1] + b[3] / 2 - h / 2, w: w, h: h });
  }
  function small(b) { return !!b && (b[3] < size.height * 0.35 || b[2] * b[3] < size.width * size.height * 0.04); }

  /* ---- magnifier: the image around the pointer, four times larger, with the overlay ---- */
  function magnify(xy, screen) {
    if (!els.magnifier || !xy) return;
    var w = Math.max(view.w / 4, 4), h = w * 0.75;
    els.magnifier.setAttribute("viewBox", [xy[0] - w / 2, xy[1] - h / 2, w, h].join(" "));
    els.magnifierBox.hidden = false;
    var host = els.scene.getBoundingClientRect();
    var left = screen[0] - host.left > host.width / 2; // keep it away from the pointer
    els.magnifierBox.classList.toggle("left", left);
  }
  function hideMagnifier() { if (els.magnifierBox) els.magnifierBox.hidden = true; }

  function nextOpen(points, from) {
    for (var i = 0; i < points.length; i++) {
      var j = (from + i) % points.length;
      if (points[j] === null) return j;
    }
    return -1;
  }

  function place(ctx, xy) {
    var s = C.clone(ctx.state);
    if (s.current < 0) return;
    s.points[s.current] = [xy[0], xy[1], s.mode];
    s.current = nextOpen(s.points, s.current + 1);
    ctx.commit(s);
  }

  function skip(ctx) {
    var s = C.clone(ctx.state);
    if (s.current < 0) return;
    s.points[s.current] = [0, 0, 0];
    s.current = nextOpen(s.points, s.current + 1);
    ctx.commit(s);
  }

  function select(ctx, index) {
    var s = C.clone(ctx.state);
    s.current = (index + s.points.length) % s.points.length;
    s.points[s.current] = null; // redo this part
    ctx.commit(s);
  }

  function setMode(ctx, mode) {
    var s = C.clone(ctx.state);
    s.mode = mode;
    ctx.commit(s);
  }

  function drawOverlay(state) {
    C.clear(els.overlay);
    var pts = state.points;
    limbs.forEach(function (limb) {
      var a = pts[limb[0] - 1], b = pts[limb[1] - 1];
      if (!a || !b || a[2] === 0 || b[2] === 0) return;
      var sa = side(names[limb[0] - 1]), sb = side(names[limb[1] - 1]);
      var colour = COLOURS[limbSide(sa, sb)];
      var attrs = { x1: a[0], y1: a[1], x2: b[0], y2: b[1], stroke: colour, "stroke-width": 3, "class": "limb",
        "vector-effect": "non-scaling-stroke", "stroke-linecap": "round", "pointer-events": "none" };
      if (a[2] === 1 || b[2] === 1) attrs["stroke-dasharray"] = "6 4";
      C.svg("line", attrs, els.overlay);
    });
    pts.forEach(function (p, i) {
      if (!p || p[2] === 0) return;
      var colour = COLOURS[side(names[i])];
      var g = C.svg("g", { "class": "kp", "data-part": i }, els.overlay);
      C.svg("circle", { cx: p[0], cy: p[1], r: radius * 1.3, fill: "none", stroke: "rgba(0,0,0,.6)", "stroke-width": 4,
        "vector-effect": "non-scaling-stroke", "pointer-events": "none" }, g);
      var attrs = { cx: p[0], cy: p[1], r: radius, "class": "kp-handle", "data-part": i, "vector-effect": "non-scaling-stroke",
        stroke: colour, "stroke-width": 3, fill: p[2] === 2 ? colour : "rgba(255,255,255,.15)" };
      if (p[2] === 1) attrs["stroke-dasharray"] = "3 2";
      var c = C.svg("circle", attrs, g);
      c.setAttribute("cursor", "move");
      var t = C.svg("title", {}, c); t.textContent = pretty(names[i]) + (p[2] === 1 ? " (occluded)" : "");
    });
  }

  function drawList(state) {
    C.clear(els.list);
    var done = 0;
    state.points.forEach(function (p, i) {
      var li = document.createElement("li");
      li.id = "part-" + i;
      li.className = "part " + side(names[i]) + (i === state.current ? " current" : "") + (p ? " done" : "");
      var status = !p ? (i === state.current ? "← now" : "") : p[2] === 2 ? "visible" : p[2] === 1 ? "occluded" : "not in image";
      var button = document.createElement("button");
      button.type = "button";
      button.className = "part-button";
      button.setAttribute("data-part", i);
      button.setAttribute("aria-current", i === state.current ? "step" : "false");
      button.textContent = pretty(names[i]) + (status ? " — " + status : "");
      li.appendChild(button);
      els.list.appendChild(li);
      if (p) done += 1;
    });
    els.done.textContent = String(done);
    els.total.textContent = String(state.points.length);
  }

  C.registerKind("keypoints", {
    setup: function (ctx) {
      els.scene = document.getElementById("scene");
      els.list = document.getElementById("part-list");
      els.current = document.getElementById("current-part");
      els.prompt = document.getElementById("prompt");
      els.done = document.getElementById("parts-done");
      els.total = document.getElementById("parts-total");
      els.modeVisible = document.getElementById("mode-visible");
      els.modeOccluded = document.getElementById("mode-occluded");
      els.modeVisible.addEventListener("click", function () { setMode(ctx, 2); });
      els.modeOccluded.addEventListener("click", function () { setMode(ctx, 1); });
      document.getElementById("skip-part").addEventListener("click", function () { skip(ctx); });
      els.list.addEventListener("click", function (e) {
        var b = e.target.closest ? e.target.closest("[data-part]") : null;
        if (b) select(ctx, parseInt(b.getAttribute("data-part"), 10));
      });
      els.scene.addEventListener("pointerdown", function (e) {
        if (e.button !== undefined && e.button !== 0) return;
        if (e.pointerType === "touch") {
          touches[e.pointerId] = [e.clientX, e.clientY];
          var ids = Object.keys(touches);
          if (ids.length === 2) {  // a second finger: pinch, and the first finger's press places nothing
            var a = touches[ids[0]], b = touches[ids[1]];
            pinch = { d: Math.hypot(a[0] - b[0], a[1] - b[1]) || 1, mid: toImage({ clientX: (a[0] + b[0]) / 2, clientY: (a[1] + b[1]) / 2 }) };
            drag = null;
            e.preventDefault();
            return;
          }
        }
        var target = e.target;
        var xy = toImage(e);
        if (!xy) return;
        var onPoint = !!(target && target.classList && target.classList.contains("kp-handle"));
        drag = { part: onPoint ? parseInt(target.getAttribute("data-part"), 10) : -1, moved: false,
          start: [e.clientX, e.clientY], at: xy, begun: false };
        try { els.scene.setPointerCapture(e.pointerId); } catch (err) { /* synthetic pointers */ }
        e.preventDefault();
      });
      els.scene.addEventListener("pointermove", function (e) {
        if (e.pointerType === "touch" && touches[e.pointerId]) touches[e.pointerId] = [e.clientX, e.clientY];
        if (pinch) {
          var ids = Object.keys(touches);
          if (ids.length === 2) {
            var a = touches[ids[0]], b = touches[ids[1]];
            var d = Math.hypot(a[0] - b[0], a[1] - b[1]) || 1;
            if (pinch.mid) zoomAt(d / pinch.d, pinch.mid[0], pinch.mid[1]);
            pinch.d = d;
            ctx.replace(ctx.state);
          }
          return;
        }
        var xy = toImage(e);
        if (e.pointerType !== "touch" || drag) magnify(xy, [e.clientX, e.clientY]);
        if (!drag || !xy) return;
        if (!drag.moved && Math.hypot(e.clientX - drag.start[0], e.clientY - drag.start[1]) < DRAG_PX) return;
        drag.moved = true;
        if (drag.part < 0) return;  // a press off every point that moved: no drag, placed where released
        if (!drag.begun) { ctx.begin(); drag.begun = true; }
        var s = C.clone(ctx.state);
        var p = s.points[drag.part];
        if (!p) return;
        s.points[drag.part] = [xy[0], xy[1], p[2]];
        ctx.replace(s);
      });
      var stop = function (e) {
        if (e && e.pointerType === "touch") delete touches[e.pointerId];
        if (pinch) { if (Object.keys(touches).length === 0) pinch = null; drag = null; return; }
        if (!drag) return;
        var d = drag;
        drag = null;
        if (d.begun) { ctx.end(); return; }
        if (e && e.type === "pointercancel") return;
        // A press that did not drag a point places the current part: where it was pressed, or (a press off
        // every point that moved) where it was released.
        var xy = d.moved ? toImage(e) : d.at;
        if (xy) place(ctx, xy);
        if (e && e.pointerType === "touch") hideMagnifier();
      };
      els.scene.addEventListener("pointerup", stop);
      els.scene.addEventListener("pointercancel", stop);
      els.scene.addEventListener("pointerleave", function (e) { if (e.pointerType !== "touch") hideMagnifier(); });
      els.scene.addEventListener("wheel", function (e) {
        var xy = toImage(e);
        if (!xy || !view) return;
        e.preventDefault();
        zoomAt(e.deltaY < 0 ? 1.25 : 0.8, xy[0], xy[1]);
        ctx.replace(ctx.state);
      }, { passive: false });
      var zoomButtons = { "zoom-in": function () { zoomCentre(1.5); }, "zoom-out": function () { zoomCentre(1 / 1.5); },
        "zoom-person": fitPerson, "zoom-reset": function () { setView({ x: 0, y: 0, w: size.width, h: size.height }); } };
      Object.keys(zoomButtons).forEach(function (id) {
        var b = document.getElementById(id);
        if (b) b.addEventListener("click", function () { zoomButtons[id](); ctx.replace(ctx.state); });
      });
    },
    load: function (p) {
      payload = p;
      names = Array.isArray(p.keypoint_names) && p.keypoint_names.length ? p.keypoint_names : COCO_NAMES;
      limbs = Array.isArray(p.skeleton) ? p.skeleton : COCO_SKELETON;
      var sc = C.scene(els.scene, p.image);
      size = { width: sc.width, height: sc.height };
      els.magnifier = document.getElementById("magnifier");
      els.magnifierBox = document.getElementById("magnifier-box");
      if (els.magnifier) {
        C.clear(els.magnifier);
        var mimg = C.svg("image", { x: 0, y: 0, width: sc.width, height: sc.height, preserveAspectRatio: "none" }, els.magnifier);
        var href = sc.image.getAttribute("href");
        if (href) mimg.setAttribute("href", href);
        C.svg("use", { href: "#keypoints-overlay" }, els.magnifier);
        hideMagnifier();
      }
      var person = { bbox: p.bbox, segmentation: p.segmentation };
      var region = C.region(els.scene, person, "outline person");
      Array.prototype.forEach.call(region.childNodes, function (n) {
        n.setAttribute("fill", "rgba(47,123,255,.12)"); n.setAttribute("stroke", "#2f7bff");
        n.setAttribute("stroke-width", "2"); n.setAttribute("vector-effect", "non-scaling-stroke");
        n.setAttribute("pointer-events", "none");
      });
      var b = p.bbox;
      els.overlay = C.svg("g", { "class": "keypoints-overlay", id: "keypoints-overlay" }, els.scene);
      if (small(b)) fitPerson(); else setView({ x: 0, y: 0, w: size.width, h: size.height });
      els.scene.setAttribute("aria-label", "Photo; the person to annotate is outlined in blue, box at " +
        Math.round(b[0]) + ", " + Math.round(b[1]));
      var points = names.map(function () { return null; });
      return { points: points, current: 0, mode: 2 };
    },
    render: function (state) {
      drawOverlay(state);
      drawList(state);
      var cur = state.current;
      els.current.textContent = cur >= 0 ? pretty(names[cur]) : "—";
      els.prompt.firstChild.textContent = cur >= 0 ? (state.mode === 1 ? "Occluded: click your best guess of the " : "Click the ") : "All parts done. ";
      if (cur < 0) els.current.textContent = "Submit, or drag points to correct";
      els.modeVisible.setAttribute("aria-pressed", String(state.mode === 2));
      els.modeOccluded.setAttribute("aria-pressed", String(state.mode === 1));
      els.scene.setAttribute("data-current", String(cur));
    },
    answer: function (state) {
      if (state.points.some(function (p) { return p === null; })) return null;
      return { keypoints: state.points.map(function (p) { return p[2] === 0 ? [0, 0, 0] : [p[0], p[1], p[2]]; }) };
    },
    confirm: function (state) {
      if (!state.points.every(function (p) { return p && p[2] === 0; })) return null;
      return "Every part is marked \u201cnot in the image\u201d: this person gets no keypoints at all. Send it like that?";
    },
    hint: function (state) {
      var left = state.points.filter(function (p) { return p === null; }).length;
      return left + " part" + (left === 1 ? "" : "s") + " left: click each, or press N when it is outside the photo.";
    },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey) return false;
      var k = e.key;
      if (k === "v" || k === "V") { setMode(ctx, 2); return true; }
      if (k === "o" || k === "O") { setMode(ctx, 1); return true; }
      if (k === "n" || k === "N" || k === "s" || k === "S") { skip(ctx); return true; }
      if (k === "+" || k === "=") { zoomCentre(1.5); ctx.replace(ctx.state); return true; }
      if (k === "-" || k === "_") { zoomCentre(1 / 1.5); ctx.replace(ctx.state); return true; }
      if (k === "z" || k === "Z") { fitPerson(); ctx.replace(ctx.state); return true; }
      if (k === "0") { setView({ x: 0, y: 0, w: size.width, h: size.height }); ctx.replace(ctx.state); return true; }
      var arrows = { ArrowLeft: [-0.2, 0], ArrowRight: [0.2, 0], ArrowUp: [0, -0.2], ArrowDown: [0, 0.2] };
      if (arrows[k]) { pan(arrows[k][0], arrows[k][1]); ctx.replace(ctx.state); return true; }
      if (k === "[" || k === "]") {
        var cur = ctx.state.current < 0 ? (k === "[" ? 0 : -1) : ctx.state.current;
        select(ctx, cur + (k === "]" ? 1 : -1));
        return true;
      }
      return false;
    },
  });
})();
