/* coco_a_actions: Visual VerbNet actions (8 groups, filter as you type) and the adverbs of the setting. */
(function () {
  "use strict";
  var C = window.Crowdset;
  var els = {};
  var withObject = false;

  function modeOf(node) { return node.getAttribute(withObject ? "data-pair" : "data-solo") === "yes"; }
  function visibleAdverbGroups() {
    return withObject ? ["location", "distance"] : ["emotion"];
  }
  function radios(category) {
    return Array.prototype.slice.call(document.querySelectorAll('input[name="adverb-' + category + '"]'));
  }
  function boxes() { return Array.prototype.slice.call(document.querySelectorAll('input[name="action"]')); }
  function offeredBoxes() {
    return boxes().filter(function (b) { return modeOf(b.closest("fieldset")); });
  }
  function norm(text) { return String(text || "").toLowerCase().replace(/_/g, " ").trim(); }

  function applyFilter() {
    var q = norm(els.filter.value);
    var any = false;
    Array.prototype.forEach.call(document.querySelectorAll("#action-groups fieldset.group"), function (group) {
      var offered = modeOf(group);
      var shown = 0;
      Array.prototype.forEach.call(group.querySelectorAll(".chip"), function (chip) {
        var match = offered && (!q || norm(chip.getAttribute("data-name")).indexOf(q) >= 0);
        chip.hidden = !match;
        if (match) shown++;
      });
      group.hidden = shown === 0;
      if (shown) any = true;
    });
    els.noMatch.hidden = any;
  }
  function firstMatch() {
    return offeredBoxes().filter(function (b) { return !b.closest(".chip").hidden; })[0] || null;
  }

  function toggleAction(ctx, id) {
    var actions = ctx.state.actions.indexOf(id) >= 0
      ? ctx.state.actions.filter(function (a) { return a !== id; })
      : ctx.state.actions.concat([id]);
    ctx.commit(Object.assign({}, ctx.state, { actions: actions }));
  }
  function setAdverb(ctx, category, id) {
    var next = Object.assign({}, ctx.state);
    next[category] = id;
    ctx.commit(next);
  }

  C.registerKind("coco_a_actions", {
    setup: function (ctx) {
      els.scene = document.getElementById("scene");
      els.filter = document.getElementById("action-filter");
      els.noMatch = document.getElementById("no-match");
      els.summary = document.getElementById("actions-summary");
      els.questionObject = document.getElementById("question-object");
      els.legendObject = document.getElementById("legend-object");
      els.objectName = document.getElementById("object-name");
      boxes().forEach(function (box) {
        box.addEventListener("change", function () { toggleAction(ctx, parseInt(box.value, 10)); });
      });
      ["emotion", "location", "distance"].forEach(function (category) {
        radios(category).forEach(function (radio) {
          radio.addEventListener("change", function () { if (radio.checked) setAdverb(ctx, category, parseInt(radio.value, 10)); });
        });
      });
      els.filter.addEventListener("input", applyFilter);
      this.ctx = ctx;
    },
    load: function (p) {
      withObject = !!p.object;
      C.scene(els.scene, p.image);
      var subject = C.region(els.scene, p.subject, "");
      Array.prototype.forEach.call(subject.childNodes, function (n) { n.setAttribute("class", "subject"); });
      if (p.object) {
        var obj = C.region(els.scene, p.object, "");
        Array.prototype.forEach.call(obj.childNodes, function (n) { n.setAttribute("class", "object"); });
      }
      els.legendObject.hidden = !withObject;
      els.objectName.textContent = p.object ? (p.object.category || "object") : "";
      els.questionObject.textContent = withObject ? " with the object in green" : "";
      Array.prototype.forEach.call(document.querySelectorAll("section.adverbs"), function (section) {
        section.hidden = visibleAdverbGroups().indexOf(section.id.replace("adverbs-", "")) < 0;
      });
      els.filter.value = "";
      applyFilter();
      return { actions: [], emotion: null, location: null, distance: null };
    },
    render: function (state) {
      boxes().forEach(function (b) { b.checked = state.actions.indexOf(parseInt(b.value, 10)) >= 0; });
      ["emotion", "location", "distance"].forEach(function (category) {
        radios(category).forEach(function (r) { r.checked = parseInt(r.value, 10) === state[category]; });
      });
      var names = boxes().filter(function (b) { return b.checked; }).map(function (b) { return b.closest(".chip").getAttribute("data-name"); });
      els.summary.textContent = names.length ? "Chosen: " + names.join(", ") : "No action chosen yet (none is a valid answer when nothing fits).";
    },
    answer: function (state) {
      var needed = visibleAdverbGroups();
      for (var i = 0; i < needed.length; i++) if (state[needed[i]] === null) return null;
      var offered = offeredBoxes().map(function (b) { return parseInt(b.value, 10); });
      return {
        visual_actions: state.actions.filter(function (id) { return offered.indexOf(id) >= 0; }),
        adverbs: needed.map(function (c) { return state[c]; }),
      };
    },
    hint: function (state) {
      var missing = visibleAdverbGroups().filter(function (c) { return state[c] === null; });
      return missing.length ? "Still to choose: " + missing.join(" and ") + "." : "";
    },
    onKey: function (e, ctx) {
      if (e.ctrlKey || e.metaKey || e.altKey) return false;
      var inFilter = e.target === els.filter;
      if (/^[0-9]$/.test(e.key)) {
        var groups = visibleAdverbGroups();
        for (var g = 0; g < groups.length; g++) {
          var hit = radios(groups[g]).filter(function (r) { return r.getAttribute("data-key") === e.key; })[0];
          if (hit) { setAdverb(ctx, groups[g], parseInt(hit.value, 10)); return true; }
        }
        return true;
      }
      if (inFilter) {
        if (e.key === "Enter") {
          if (!els.filter.value) { ctx.submitByKey(e); return true; }
          var first = firstMatch();
          if (first) toggleAction(ctx, parseInt(first.value, 10));
          els.filter.value = "";
          applyFilter();
          return true;
        }
        if (e.key === "Escape") { els.filter.value = ""; applyFilter(); return true; }
        if (e.key === "ArrowDown") { var m = firstMatch(); if (m) m.focus(); return true; }
        return false;
      }
      if (e.key === "Escape") { els.filter.value = ""; applyFilter(); return true; }
      if (e.key.length === 1 && /[a-z]/i.test(e.key)) {
        els.filter.focus();
        els.filter.value += e.key;
        applyFilter();
        return true;
      }
      if (e.key === "/") { els.filter.focus(); return true; }
      return false;
    },
  });
})();
