/* coco_a_interactions: toggle the candidates the blue subject interacts with; an occluded flag. */
(function () {
  "use strict";
  var C = window.Crowdset;
  var els = {};
  var candidates = [];
  var nodes = {}; // ann_id -> {shape: <g>, item: <button>}

  function area(c) {
    var b = c.bbox || [0, 0, 0, 0];
    return Math.abs(b[2] * b[3]);
  }
  function keyFor(index) { return index < 9 ? String(index + 1) : index === 9 ? "0" : ""; }

  function toggle(ctx, annId) {
    var s = ctx.state;
    if (s.occluded) return;
    var selected = s.selected.indexOf(annId) >= 0
      ? s.selected.filter(function (id) { return id !== annId; })
      : s.selected.concat([annId]);
    ctx.commit({ occluded: false, selected: selected });
  }
  function setOccluded(ctx, value) {
    ctx.commit({ occluded: value, selected: value ? [] : ctx.state.selected });
  }

  C.registerKind("coco_a_interactions", {
    setup: function (ctx) {
      els.scene = document.getElementById("scene");
      els.list = document.getElementById("candidate-list");
      els.occluded = document.getElementById("occluded");
      els.summary = document.getElementById("selection-summary");
      els.occluded.addEventListener("change", function () { setOccluded(ctx, els.occluded.checked); });
      this.ctx = ctx;
    },
    load: function (p) {
      var ctx = this.ctx;
      candidates = p.candidates || [];
      nodes = {};
      var sc = C.scene(els.scene, p.image);
      var subject = C.region(els.scene, p.subject, "subject-region");
      subject.setAttribute("pointer-events", "none");
      Array.prototype.forEach.call(subject.childNodes, function (n) { n.setAttribute("class", "subject"); });
      // Big candidates first so that small ones lie on top and stay clickable.
      var order = candidates.map(function (c, i) { return i; }).sort(function (a, b) { return area(candidates[b]) - area(candidates[a]); });
      order.forEach(function (i) {
        var c = candidates[i];
        var g = C.region(els.scene, c, "candidate");
        g.setAttribute("data-ann-id", String(c.ann_id));
        Array.prototype.forEach.call(g.childNodes, function (n) { n.setAttribute("pointer-events", "fill"); });
        var title = C.svg("title", null, g);
        title.textContent = (i + 1) + ": " + (c.category || "object");
        g.addEventListener("click", function () { toggle(ctx, c.ann_id); });
        g.addEventListener("pointerenter", function () { if (nodes[c.ann_id]) nodes[c.ann_id].item.classList.add("hover"); });
        g.addEventListener("pointerleave", function () { if (nodes[c.ann_id]) nodes[c.ann_id].item.classList.remove("hover"); });
        nodes[c.ann_id] = { shape: g };
      });
      var fontSize = Math.max(12, Math.round(Math.max(sc.width, sc.height) / 40));
      candidates.forEach(function (c, i) {
        var b = c.bbox || [0, 0, 0, 0];
        var t = C.svg("text", { x: b[0] + 4, y: b[1] + fontSize + 2, "class": "tag", "pointer-events": "none", "font-size": fontSize }, els.scene);
        t.textContent = String(i + 1);
      });
      C.clear(els.list);
      candidates.forEach(function (c, i) {
        var li = document.createElement("li");
        var button = document.createElement("button");
        button.type = "button";
        button.id = "candidate-" + c.ann_id;
        button.setAttribute("aria-pressed", "false");
        var num = document.createElement("span"); num.className = "num"; num.textContent = String(i + 1);
        var name = document.createElement("span"); name.textContent = c.category || "object";
        button.appendChild(num); button.appendChild(name);
        var key = keyFor(i);
        if (key) { var k = document.createElement("kbd"); k.textContent = key; button.appendChild(k); }
        button.addEventListener("click", function () { toggle(ctx, c.ann_id); });
        button.addEventListener("pointerenter", function () { nodes[c.ann_id].shape.classList.add("hover"); });
        button.addEventListener("pointerleave", function () { nodes[c.ann_id].shape.classList.remove("hover"); });
        li.appendChild(button);
        els.list.appendChild(li);
        nodes[c.ann_id].item = button;
      });
      if (!candidates.length) {
        var empty = document.createElement("li");
        empty.className = "hint";
        empty.textContent = "There are no candidates in this photo.";
        els.list.appendChild(empty);
      }
      return { occluded: false, selected: [] };
    },
    render: function (state) {
      candidates.forEach(function (c) {
        var on = state.selected.indexOf(c.ann_id) >= 0;
        var n = nodes[c.ann_id];
        n.shape.classList.toggle("selected", on);
        n.item.setAttribute("aria-pressed", String(on));
        n.item.disabled = state.occluded;
      });
      els.scene.classList.toggle("locked", state.occluded);
      els.occluded.checked = state.occluded;
      var names = candidates.filter(function (c) { return state.selected.indexOf(c.ann_id) >= 0; })
        .map(function (c) { return (candidates.indexOf(c) + 1) + " " + (c.category || "object"); });
      els.summary.textContent = state.occluded
        ? "Answer: the person is mostly occluded or invisible."
        : names.length ? "Selected: " + names.join(", ") : "Nothing selected: the answer is \"no interactions\".";
      document.getElementById("submit-button").firstChild.textContent =
        !state.occluded && !names.length ? "Submit: no interactions " : "Submit ";
    },
    answer: function (state) {
      if (state.occluded) return { occluded: true, interactions: [] };
      var ids = candidates.map(function (c) { return c.ann_id; }).filter(function (id) { return state.selected.indexOf(id) >= 0; });
      return { occluded: false, interactions: ids };
    },
    describe: function (answer) {
      if (answer.occluded) return "the person is mostly occluded or invisible";
      if (!answer.interactions.length) return "no interactions";
      return "interacts with " + answer.interactions.map(function (id) {
        var i = candidates.map(function (c) { return c.ann_id; }).indexOf(id);
        return i < 0 ? String(id) : (i + 1) + " " + (candidates[i].category || "object");
      }).join(", ");
    },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey) return false;
      if (/^[0-9]$/.test(e.key)) {
        var index = e.key === "0" ? 9 : parseInt(e.key, 10) - 1;
        if (index < candidates.length) toggle(ctx, candidates[index].ann_id);
        return true;
      }
      if (e.key === "o" || e.key === "O") { setOccluded(ctx, !ctx.state.occluded); return true; }
      return false;
    },
  });
})();
