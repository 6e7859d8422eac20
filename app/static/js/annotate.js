/*
 * crowdset annotator core: lease → render → answer → next lease, shared by every task kind.
 *
 * A kind registers itself with Crowdset.registerKind(name, impl) where impl has
 *   setup(ctx)            bind DOM handlers once
 *   load(payload, ctx)    draw the task; return its initial state (plain JSON data)
 *   render(state, ctx)    update the DOM from a state (after every change and undo)
 *   answer(state)         the answer object, or null while the answer is not valid yet
 *   hint(state)           optional: a short text saying what is still missing
 *   onKey(event, ctx)     optional: handle a key; return true when handled
 *   confirm(state)        optional: a question to ask before this answer is sent (e.g. "no part placed?")
 *   describe(answer)      optional: an answer in words (the practice round's feedback)
 * The core owns undo (a stack of states), time on task, submission with retries, platform hand-off
 * (MTurk external submit, completion page) and the messages a worker sees, and the rules that keep a
 * worker from sending what they did not choose: Enter submits only a state the worker changed, never on
 * auto-repeat and never before the kind's minimum time on task; a pointer click leaves no button focused
 * (so Enter cannot press it again); an image that fails to load blocks Submit and offers "report a
 * problem", which gives the task back. The answer in progress is kept per assignment in localStorage, so
 * a reload resumes it.
 */
(function () {
  "use strict";

  var kinds = {};
  var IDLE_MS = 60000; // time without any input that stops counting as time on task

  function registerKind(name, impl) { kinds[name] = impl; tryBoot(); }

  function $(id) { return document.getElementById(id); }

  function clone(value) { return value === undefined ? undefined : JSON.parse(JSON.stringify(value)); }

  function newSubmissionId() {
    if (window.crypto && typeof window.crypto.randomUUID === "function") return window.crypto.randomUUID();
    var bytes = new Uint8Array(16);
    if (window.crypto && window.crypto.getRandomValues) window.crypto.getRandomValues(bytes);
    else for (var i = 0; i < 16; i++) bytes[i] = Math.floor(Math.random() * 256);
    return Array.prototype.map.call(bytes, function (b) { return (b + 256).toString(16).slice(1); }).join("");
  }

  /* Images come from our media root (/media/<path>) or an external http(s) URL; anything else is refused. */
  function mediaUrl(raw) {
    if (typeof raw !== "string" || !raw) return "";
    var candidate = raw;
    if (!/^[a-z][a-z0-9+.-]*:/i.test(raw) && raw.charAt(0) !== "/") candidate = "/media/" + raw;
    var url;
    try { url = new URL(candidate, window.location.origin); } catch (e) { return ""; }
    if (url.protocol !== "http:" && url.protocol !== "https:") return "";
    if (url.origin === window.location.origin && url.pathname.indexOf("/media/") !== 0) return "";
    return url.href;
  }

  /* Active time: counted while the page is visible and the worker touched it in the last minute. */
  function ActiveTimer() {
    this.reset();
    var self = this;
    var touch = function () { self.tick(); self.lastInput = performance.now(); };
    ["pointerdown", "pointermove", "keydown", "wheel", "touchstart", "scroll"].forEach(function (type) {
      window.addEventListener(type, touch, { passive: true, capture: true });
    });
    document.addEventListener("visibilitychange", function () { self.tick(); });
    window.setInterval(function () { self.tick(); }, 1000);
  }
  ActiveTimer.prototype.reset = function () {
    this.activeMs = 0;
    this.running = false;
    this.lastTick = performance.now();
    this.lastInput = this.lastTick;
  };
  ActiveTimer.prototype.start = function () {
    this.reset();
    this.running = true;
  };
  ActiveTimer.prototype.tick = function () {
    var now = performance.now();
    if (this.running && document.visibilityState !== "hidden" && this.lastTick - this.lastInput < IDLE_MS) {
      this.activeMs += now - this.lastTick;
    }
    this.lastTick = now;
  };
  ActiveTimer.prototype.ms = function () { this.tick(); return Math.max(0, Math.round(this.activeMs)); };

  function storage(kind) {
    try { return kind === "session" ? window.sessionStorage : window.localStorage; } catch (e) { return null; }
  }

  function errorDetail(body) {
    if (!body) return "";
    var d = body.detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) {
      return d.map(function (item) {
        if (item && typeof item === "object") {
          var where = Array.isArray(item.loc) ? item.loc.filter(function (p) { return p !== "body"; }).join(".") : "";
          return (where ? where + ": " : "") + (item.msg || JSON.stringify(item));
        }
        return String(item);
      }).join("; ");
    }
    if (d && typeof d === "object") return d.message || JSON.stringify(d);
    return "";
  }

  function App(data, kind) {
    this.data = data;
    this.kind = kind;
    this.lease = data.lease;
    this.state = null;
    this.history = [];
    this.pending = null; // state saved at the start of a drag, pushed on its end
    this.busy = false;
    this.stored = false;
    this.timer = new ActiveTimer();
    this.submissionId = newSubmissionId();
    this.minMs = Math.max(0, Number(data.min_seconds_on_task) || 0) * 1000;
    this.dwellTimer = null;
    this.broken = [];  // image URLs of this task that failed to load
    this.asked = false; // the kind's confirm question was answered "send it"
    this.submitted = 0; // answers of this worker in this project, as the server counts them
    this.cap = data.progress && data.progress.max_tasks ? Number(data.progress.max_tasks) : 0;
    this.practiceRun = null; // {index, done: {item: true}} while the practice round runs
    this.els = {
      submit: $("submit-button"), undo: $("undo-button"), message: $("message"), hint: $("hint"),
      progress: $("progress-count"), instructions: $("instructions"), start: $("start-button"),
      help: $("help-button"), closeHelp: $("close-help-button"), total: $("progress-total"),
      report: $("report-button"),
    };
  }

  App.prototype.boot = function () {
    var self = this;
    this.kind.setup(this);
    this.els.submit.addEventListener("click", function () { self.submit(); });
    this.els.undo.addEventListener("click", function () { self.undo(); });
    if (this.els.start) this.els.start.addEventListener("click", function () { self.closeInstructions(); window.scrollTo(0, 0); });
    if (this.els.help) this.els.help.addEventListener("click", function () { self.toggleInstructions(); });
    if (this.els.closeHelp) this.els.closeHelp.addEventListener("click", function () { self.closeInstructions(); });
    if (this.els.report) this.els.report.addEventListener("click", function () { self.offerReport(); });
    document.addEventListener("keydown", function (e) { self.onKey(e); });
    // A button clicked with a pointer gives up the focus: Enter must submit, not press it again.
    document.addEventListener("click", function (e) {
      var b = e.target && e.target.closest ? e.target.closest("button, input[type=checkbox], input[type=radio]") : null;
      if (b && e.detail > 0 && b !== self.els.submit && b.blur) b.blur();
    }, true);
    this.showProgress();
    var seen = this.instructionsSeen();
    if (seen || this.data.preview) {
      if (!this.data.preview) this.els.instructions.hidden = true;
      document.body.classList.remove("intro");
    } else {
      this.els.instructions.hidden = false;
      document.body.classList.add("intro");
      if (this.els.start) this.els.start.focus();
    }
    if (!document.body.classList.contains("intro")) this.startTimer();
    if (this.els.start) this.els.start.disabled = false;
    if (this.lease || this.data.preview) {
      if (this.lease) this.loadTask(this.lease);
      this.ready();
    } else {
      this.openSession();  // the page's GET leased nothing: the session POST, then the first lease
    }
  };
  App.prototype.ready = function () { document.body.setAttribute("data-ready", "1"); };
  App.prototype.finish = function () { window.location.assign(this.data.done_url); };

  /* ---- the worker session: opened (or resumed) by a same-origin JSON POST that sets an HttpOnly cookie ---- */
  App.prototype.openSession = function () {
    var self = this;
    var retry = { label: "Try again", id: "retry-button", run: function () { self.openSession(); } };
    this.post(this.data.session_url, this.data.claim || {}).then(function (res) {
      return res.text().then(function (text) {
        var json = null;
        try { json = text ? JSON.parse(text) : null; } catch (e) { json = null; }
        if (res.status === 200 || res.status === 201) {
          if (json && typeof json.submitted === "number") self.submitted = json.submitted;
          if (json && json.max_tasks) self.cap = Number(json.max_tasks);
          self.showProgress();
          if (self.practiceDue()) self.startPractice(); else self.nextTask(true);
          return;
        }
        var detail = errorDetail(json);
        if (res.status === 409) {
          self.say("error", "This worker id is already in use in another browser or device. Continue there, " +
            "or contact the study's researchers." + (detail ? " (" + detail + ")" : ""));
        } else {
          self.say("error", "Could not start (HTTP " + res.status + (detail ? ": " + detail : "") + ").",
            res.status === 429 ? [retry] : []);
        }
        self.ready();
      });
    }, function () {
      self.say("error", "Could not reach the server to start.", [retry]);
      self.ready();
    });
  };

  /* ---- instructions ---- */
  App.prototype.instructionsKey = function () { return "crowdset.instructions." + this.data.project.id; };
  App.prototype.instructionsSeen = function () {
    var s = storage("local");
    try { return !!(s && s.getItem(this.instructionsKey())); } catch (e) { return false; }
  };
  App.prototype.closeInstructions = function () {
    var wasIntro = document.body.classList.contains("intro");
    var s = storage("local");
    try { if (s) s.setItem(this.instructionsKey(), "1"); } catch (e) { /* private mode */ }
    this.els.instructions.hidden = true;
    document.body.classList.remove("intro");
    if (this.els.help) this.els.help.setAttribute("aria-expanded", "false");
    if (wasIntro) this.startTimer();
  };
  App.prototype.toggleInstructions = function () {
    if (this.els.instructions.hidden) {
      this.els.instructions.hidden = false;
      if (this.els.help) this.els.help.setAttribute("aria-expanded", "true");
      this.els.instructions.scrollIntoView({ block: "start" });
    } else {
      this.closeInstructions();
    }
  };

  /* ---- progress: the server's count of this worker's answers, "k of n" where the project caps it ---- */
  App.prototype.showProgress = function () {
    if (this.els.progress) this.els.progress.textContent = String(this.submitted);
    if (this.els.total) {
      this.els.total.textContent = this.cap ? String(this.cap) : "";
      var box = this.els.total.parentNode;
      if (box && box.classList) box.classList.toggle("capped", !!this.cap);
    }
  };
  App.prototype.countDone = function () {
    this.submitted += 1;
    this.showProgress();
  };

  /* ---- the answer in progress, kept per assignment so that a reload resumes it ---- */
  App.prototype.draftKey = function (lease) {
    return "crowdset.draft." + this.data.project.id + "." + ((lease || this.lease || {}).assignment_id || "");
  };
  App.prototype.saveDraft = function () {
    if (!this.lease || !this.lease.assignment_id || this.stored || this.state === null) return;
    var s = storage("local");
    try { if (s) s.setItem(this.draftKey(), JSON.stringify({ state: this.state, history: this.history.slice(-50) })); }
    catch (e) { /* full or private mode: the draft is only a convenience */ }
  };
  App.prototype.dropDrafts = function (keep) {
    var s = storage("local");
    if (!s) return;
    var prefix = "crowdset.draft." + this.data.project.id + ".";
    try {
      for (var i = s.length - 1; i >= 0; i--) {
        var k = s.key(i);
        if (k && k.indexOf(prefix) === 0 && k !== keep) s.removeItem(k);
      }
    } catch (e) { /* ignore */ }
  };
  App.prototype.readDraft = function (lease) {
    var s = storage("local");
    try {
      var raw = s && s.getItem(this.draftKey(lease));
      var d = raw ? JSON.parse(raw) : null;
      return d && d.state !== undefined && d.state !== null ? d : null;
    } catch (e) { return null; }
  };

  /* ---- state and undo ---- */
  App.prototype.loadTask = function (lease) {
    this.lease = lease;
    this.history = [];
    this.pending = null;
    this.stored = false;
    this.submissionId = newSubmissionId();
    this.broken = [];
    this.asked = false;
    document.body.removeAttribute("data-image-failed");
    this.state = this.kind.load(clone(lease.task.payload), this);
    var draft = lease.assignment_id ? this.readDraft(lease) : null;
    this.dropDrafts(lease.assignment_id ? this.draftKey(lease) : null);
    if (draft) {
      this.state = draft.state;
      this.history = Array.isArray(draft.history) ? draft.history : [];
    }
    this.clearMessage();
    if (draft) this.say("info", "Your answer in progress was restored.");
    this.refresh();
    this.watchImages();
    document.body.setAttribute("data-task-id", lease.task.id == null ? "" : String(lease.task.id));
  };
  App.prototype.startTimer = function () { this.timer.start(); this.refresh(); };
  /* Milliseconds of active time still needed before this task may be submitted. */
  App.prototype.dwellLeft = function () {
    if (!this.minMs || !this.timer.running) return this.minMs && !this.timer.running ? this.minMs : 0;
    return Math.max(0, this.minMs - this.timer.ms());
  };

  /* ---- the practice round: items with known answers before real tasks. The server keeps the first answer
     to each item and the score; it gives an item's expected answer only once the item is answered. ---- */
  App.prototype.practiceDue = function () {
    var p = this.data.practice;
    return !!(p && p.payloads && p.payloads.length && !this.data.preview);
  };
  App.prototype.practiceGet = function () {
    return window.fetch(this.data.practice.check_url, {
      method: "GET", credentials: "same-origin", cache: "no-store",
      headers: { "Content-Type": "application/json", "Accept": "application/json" },
    });
  };
  /* Where this worker's round stands on the server (after a reload too): the first item not answered yet,
     the real tasks once the round is complete and passed, or the refusal. */
  App.prototype.startPractice = function () {
    var self = this, retry = { label: "Try again", id: "retry-button", run: function () { self.startPractice(); } };
    this.practiceGet().then(function (res) {
      return res.json().then(function (body) { return { ok: res.ok, status: res.status, body: body }; });
    }).then(function (r) {
      if (!r.ok) { self.say("error", "Could not load the practice round (HTTP " + r.status + ").", [retry]); self.ready(); return; }
      var done = {};
      (r.body.answered || []).forEach(function (a) { done[a.item] = true; });
      self.practiceRun = { done: done, index: 0 };
      if (r.body.complete) { self.endPractice(r.body, true); return; }
      document.body.classList.add("practice");
      self.practiceRun.index = self.nextPracticeItem(-1);
      self.showPractice(true);
    }, function () {
      self.say("error", "Could not reach the server to load the practice round.", [retry]);
      self.ready();
    });
  };
  App.prototype.nextPracticeItem = function (after) {
    var n = this.data.practice.payloads.length;
    for (var i = after + 1; i < n; i++) if (!this.practiceRun.done[i]) return i;
    for (var j = 0; j <= after && j < n; j++) if (!this.practiceRun.done[j]) return j;
    return -1;
  };
  App.prototype.showPractice = function (first) {
    var p = this.data.practice, i = this.practiceRun.index;
    this.loadTask({ assignment_id: null, submit_token: null, expires_at: null,
      task: { id: "practice-" + (i + 1), kind: this.data.project.kind, payload: p.payloads[i] } });
    this.say("info", "Practice " + (i + 1) + " of " + p.payloads.length + ": not recorded as data. After you " +
      "submit you will see the expected answer; your first answer to each item counts." +
      (p.min_correct ? " You need " + p.min_correct + " right to go on." : ""));
    if (first) { if (!document.body.classList.contains("intro")) this.startTimer(); this.ready(); }
    else { this.startTimer(); window.scrollTo(0, 0); }
  };
  /* The round is over: real tasks if the score is enough, else the refusal (the lease would refuse them too). */
  App.prototype.endPractice = function (summary, first) {
    var p = this.data.practice;
    if (summary.qualified === false) {
      this.say("error", "You got " + summary.correct_total + " of " + p.payloads.length + " practice items right and " +
        summary.needed + " were needed, so there are no tasks for you in this study. Thank you for trying.");
      document.body.setAttribute("data-practice", "failed");
      if (first) this.ready();
      return;
    }
    this.practiceRun = null;
    document.body.classList.remove("practice");
    this.nextTask(first);
  };
  App.prototype.checkPractice = function (answer) {
    var self = this, run = this.practiceRun, p = this.data.practice;
    this.busy = true;
    this.refresh();
    this.post(p.check_url, { item: run.index, answer: answer }).then(function (res) {
      return res.json().then(function (body) { return { ok: res.ok, status: res.status, body: body }; });
    }).then(function (r) {
      self.busy = false;
      if (!r.ok) { self.refresh(); self.say("error", "The practice answer was not checked (HTTP " + r.status + ")."); return; }
      run.done[run.index] = true;
      self.stored = true;
      self.refresh();
      var b = r.body, last = b.complete;
      var text = (b.first ? "" : "You had answered this item already: your first answer counts. ") +
        (b.correct ? "Right! " : "Not quite. ") + (b.explanation || "") +
        (b.correct ? "" : " The expected answer: " + (self.kind.describe ? self.kind.describe(b.expected) : JSON.stringify(b.expected)) + ".");
      if (last && b.qualified === false) {
        self.say("error", text + " You got " + b.correct_total + " of " + p.payloads.length + " right and " +
          b.needed + " were needed, so there are no tasks for you in this study. Thank you for trying.");
        document.body.setAttribute("data-practice", "failed");
        return;
      }
      var next = { label: last ? "Start the real tasks" : "Next practice item", id: "practice-next", run: function () {
        if (last) self.endPractice(b, false);
        else { run.index = self.nextPracticeItem(run.index); self.showPractice(false); }
      } };
      self.say(b.correct ? "ok" : "warn", text, [next]);
      document.body.setAttribute("data-practice", last ? "done" : "feedback");
    }, function () {
      self.busy = false;
      self.refresh();
      self.say("error", "Could not reach the server to check the practice answer.");
    });
  };

  /* ---- images that fail to load: no answer can be given; the task can be reported and given back ---- */
  App.prototype.watchImages = function () {
    var self = this;
    var lease = this.lease;
    var urls = [];
    var root = $("workspace") || document;
    Array.prototype.forEach.call(root.querySelectorAll("image, img"), function (node) {
      var u = node.getAttribute("href") || node.getAttribute("src");
      if (u && urls.indexOf(u) < 0) urls.push(u);
    });
    urls.forEach(function (u) {
      var probe = new Image();
      probe.onerror = function () { if (self.lease === lease) self.imageFailed(u); };
      probe.src = u;
    });
  };
  App.prototype.imageFailed = function (url) {
    if (this.broken.indexOf(url) >= 0) return;
    this.broken.push(url);
    document.body.setAttribute("data-image-failed", "1");
    this.refresh();
    var self = this;
    this.say("error", "An image of this task did not load, so it cannot be answered. Report the problem to " +
      "get another task.", [{ label: "Report a problem and skip", id: "report-image-button",
        run: function () { self.reportProblem("image_failed"); } }]);
  };
  App.prototype.offerReport = function () {
    if (!this.lease || this.stored || this.busy || this.data.preview) return;
    var self = this;
    this.say("info", "What is wrong with this task? It goes back to the pool and you get another one.", [
      { label: "An image does not load", id: "report-image-failed", run: function () { self.reportProblem("image_failed"); } },
      { label: "It cannot be answered", id: "report-unanswerable", run: function () { self.reportProblem("unanswerable"); } },
      { label: "Cancel", id: "report-cancel", run: function () { self.clearMessage(); } },
    ]);
  };
  App.prototype.reportProblem = function (problem) {
    var self = this;
    var lease = this.lease;
    if (!lease || !lease.assignment_id || this.busy || this.stored) return;
    this.busy = true;
    this.refresh();
    var body = { assignment_id: lease.assignment_id, submit_token: lease.submit_token, problem: problem,
      detail: this.broken.slice(0, 3).join(" ") };
    this.post(this.data.problem_url, body).then(function (res) {
      self.busy = false;
      if (res.ok) {
        self.stored = true;
        self.dropDrafts(null);
        self.refresh();
        self.say("ok", "Thank you, the problem was reported. Loading another task…");
        if (self.data.mturk) { self.finish(); return; }
        self.nextTask();
      } else {
        self.refresh();
        self.say("error", "The report was not accepted (HTTP " + res.status + ").");
      }
    }, function () {
      self.busy = false;
      self.refresh();
      self.say("error", "Could not reach the server to report the problem.");
    });
  };
  App.prototype.commit = function (next) {
    if (JSON.stringify(next) === JSON.stringify(this.state)) return;
    this.history.push(clone(this.state));
    this.state = next;
    this.asked = false;
    this.refresh();
    this.saveDraft();
  };
  App.prototype.replace = function (next) { this.state = next; this.refresh(); };
  App.prototype.begin = function () { this.pending = clone(this.state); };
  App.prototype.end = function () {
    if (this.pending !== null && JSON.stringify(this.pending) !== JSON.stringify(this.state)) this.history.push(this.pending);
    this.pending = null;
    this.refresh();
    this.saveDraft();
  };
  App.prototype.undo = function () {
    if (!this.history.length || this.busy) return;
    this.state = this.history.pop();
    this.refresh();
    this.saveDraft();
  };
  App.prototype.refresh = function () {
    if (this.state === null) return;
    this.kind.render(this.state, this);
    var answer = this.kind.answer(this.state);
    var blocked = this.data.preview || this.busy || this.stored || !this.lease || this.broken.length > 0;
    var wait = this.dwellLeft();
    this.els.submit.disabled = blocked || answer === null || wait > 0;
    this.els.undo.disabled = this.busy || this.stored || this.history.length === 0;
    if (this.els.report) this.els.report.disabled = this.data.preview || this.busy || this.stored || !this.lease || !!this.practiceRun;
    var hint = "";
    if (this.data.preview) hint = "Preview: accept the HIT to start working.";
    else if (answer === null && this.kind.hint) hint = this.kind.hint(this.state) || "";
    else if (wait > 0 && answer !== null) hint = "Take a moment to check your answer.";
    if (this.els.hint) this.els.hint.textContent = hint;
    if (this.dwellTimer) window.clearTimeout(this.dwellTimer);
    this.dwellTimer = null;
    var self = this;
    if (wait > 0 && !blocked) this.dwellTimer = window.setTimeout(function () { self.refresh(); }, Math.min(wait, 1000) + 25);
  };

  /* ---- keyboard ---- */
  App.prototype.typing = function (target) {
    if (!target || !target.tagName) return false;
    var tag = target.tagName.toLowerCase();
    return tag === "textarea" || (tag === "input" && /^(text|search|number|email)$/i.test(target.type || "text"));
  };
  App.prototype.onKey = function (e) {
    if (e.defaultPrevented) return;
    var intro = document.body.classList.contains("intro");
    if (intro) {
      if (e.key === "Enter" && e.target === document.body) { e.preventDefault(); this.closeInstructions(); }
      return;
    }
    var typing = this.typing(e.target);
    if ((e.ctrlKey || e.metaKey) && !e.altKey && (e.key === "z" || e.key === "Z")) {
      if (typing && e.target.value) return; // let the field undo its own text
      e.preventDefault(); this.undo(); return;
    }
    if (e.key === "Enter" && (e.ctrlKey || e.metaKey || (!typing && !e.altKey && !e.shiftKey && !this.buttonFocused(e.target)))) {
      e.preventDefault();
      this.submitByKey(e);
      return;
    }
    if (e.repeat && e.key === "Enter") { e.preventDefault(); return; }  // a held Enter presses no button
    if (this.kind.onKey && this.kind.onKey(e, this)) { e.preventDefault(); return; }
    if (typing || e.ctrlKey || e.metaKey || e.altKey) return;
    if (e.key === "u" || e.key === "U" || e.key === "Backspace") { e.preventDefault(); this.undo(); return; }
    if (e.key === "?" || e.key === "h" || e.key === "H") { e.preventDefault(); this.toggleInstructions(); }
  };
  /* Enter submits only a deliberate state: a fresh press (not auto-repeat), on a state the worker made
     (not the task as it loaded), after the kind's minimum time on task. */
  App.prototype.submitByKey = function (e) {
    if (e.repeat) return;
    if (!this.lease || this.stored || this.busy) return;
    if (this.history.length === 0 && this.kind.answer(this.state) !== null) {
      if (this.els.hint) this.els.hint.textContent = "Nothing changed yet: make your choice, or press the Submit button to send this answer as it is.";
      return;
    }
    if (this.dwellLeft() > 0) {
      if (this.els.hint) this.els.hint.textContent = "Too quick: look at the task once more, then press Enter again.";
      return;
    }
    this.submit();
  };
  App.prototype.buttonFocused = function (target) {
    return !!(target && target.tagName && target.tagName.toLowerCase() === "button");
  };

  /* ---- messages ---- */
  App.prototype.clearMessage = function () {
    this.els.message.className = "message";
    this.els.message.textContent = "";
  };
  App.prototype.say = function (level, text, actions) {
    var box = this.els.message;
    box.className = "message " + level;
    box.setAttribute("data-level", level);
    box.textContent = "";
    var p = document.createElement("div");
    p.textContent = text;
    box.appendChild(p);
    if (actions && actions.length) {
      var row = document.createElement("div");
      row.className = "message-actions";
      actions.forEach(function (a) {
        var b = document.createElement("button");
        b.type = "button";
        b.textContent = a.label;
        if (a.id) b.id = a.id;
        b.addEventListener("click", a.run);
        row.appendChild(b);
      });
      box.appendChild(row);
    }
  };

  /* ---- submission ---- */
  App.prototype.post = function (url, body) {
    return window.fetch(url, {
      method: "POST", credentials: "same-origin", cache: "no-store",
      headers: { "Content-Type": "application/json", "Accept": "application/json" },
      body: JSON.stringify(body),
    });
  };
  App.prototype.submit = function () {
    var self = this;
    if (this.busy || this.stored || this.data.preview || !this.lease || this.broken.length) return;
    var answer = this.kind.answer(this.state);
    if (answer === null || this.dwellLeft() > 0) return;
    var question = this.kind.confirm ? this.kind.confirm(this.state) : null;
    if (question && !this.asked) {
      this.say("warn", question, [
        { label: "Yes, submit it", id: "confirm-submit", run: function () { self.asked = true; self.submit(); } },
        { label: "No, go back", id: "confirm-cancel", run: function () { self.clearMessage(); } },
      ]);
      return;
    }
    if (this.practiceRun) { this.checkPractice(answer); return; }
    this.busy = true;
    this.refresh();
    this.say("info", "Saving your answer…");
    var lease = this.lease;
    var body = {
      submit_token: lease.submit_token, answer: answer,
      client_submission_id: this.submissionId, active_ms: this.timer.ms(),
      // The next task comes back with the answer (one round trip per task); not on MTurk, whose HIT ends here.
      lease_next: !this.data.mturk,
    };
    var url = "/api/v1/assignments/" + encodeURIComponent(lease.assignment_id) + "/answer";
    this.post(url, body).then(function (res) {
      return res.text().then(function (text) {
        var json = null;
        try { json = text ? JSON.parse(text) : null; } catch (e) { json = null; }
        return { status: res.status, ok: res.ok, body: json };
      });
    }).then(function (r) {
      self.busy = false;
      if (r.ok) self.stored = true;
      self.refresh();
      if (r.ok) self.afterStored(r.body || {});
      else self.refused(r.status, errorDetail(r.body));
    }, function () {
      self.busy = false;
      self.refresh();
      self.say("error", "Could not reach the server. Your answer is still here: press Submit to send it again.");
    });
  };
  App.prototype.refused = function (status, detail) {
    var self = this;
    var skip = { label: "Skip to the next task", id: "skip-button", run: function () { self.nextTask(); } };
    if (status === 409) {
      this.say("error", "The time for this task ran out and it was given to someone else, so the server did not keep " +
        "this answer. Your answer is still on screen.", this.data.mturk ? [] : [skip]);
    } else if (status === 422) {
      this.say("error", "The server did not accept this answer: " + (detail || "it is not valid") +
        ". Please check it and submit again.");
    } else if (status === 403) {
      this.say("error", "The server refused this answer" + (detail ? ": " + detail : ".") +
        " Your answer is still on screen.");
    } else if (status === 429) {
      this.say("error", "Too many requests; wait a moment and press Submit again. Your answer is kept.");
    } else {
      this.say("error", "The server could not save the answer (HTTP " + status + (detail ? ": " + detail : "") +
        "). Your answer is still here: press Submit to send it again.");
    }
  };
  App.prototype.afterStored = function (body) {
    this.countDone();
    this.dropDrafts(null);
    var s = storage("local");
    try { if (s) s.setItem(this.instructionsKey(), "1"); } catch (e) { /* ignore */ }
    if (this.data.mturk) { this.mturkSubmit(body.receipt || ""); return; }
    if (body.next_status === "leased" && body.next) { this.showTask(body.next); return; }
    if (body.next_status === "nothing_left") { this.finish(); return; }
    this.say("ok", "Saved. Loading the next task…");
    this.nextTask();  // no lease came with the answer ("retry"): ask the lease route
  };
  App.prototype.showTask = function (lease) {
    this.loadTask(lease);
    this.startTimer();
    window.scrollTo(0, 0);
  };
  App.prototype.mturkSubmit = function (receipt) {
    this.say("ok", "Saved. Sending the HIT to Mechanical Turk…");
    var m = this.data.mturk;
    var form = document.createElement("form");
    form.method = "POST";
    form.action = m.submit_url;
    form.id = "mturk-form";
    [["assignmentId", m.assignment_id], ["receipt", receipt]].forEach(function (pair) {
      var input = document.createElement("input");
      input.type = "hidden"; input.name = pair[0]; input.value = pair[1];
      form.appendChild(input);
    });
    document.body.appendChild(form);
    form.submit();
  };
  /* The next lease, for the session the cookie carries (the body names nobody). */
  App.prototype.nextTask = function (first) {
    var self = this;
    var url = "/api/v1/projects/" + encodeURIComponent(this.data.project.id) + "/assignments";
    var retry = { label: "Try again", id: "retry-button", run: function () { self.nextTask(first); } };
    this.post(url, {}).then(function (res) {
      if (res.status === 204) { self.finish(); return null; }
      return res.text().then(function (text) {
        var json = null;
        try { json = text ? JSON.parse(text) : null; } catch (e) { json = null; }
        if (res.status === 201 || res.status === 200) {
          if (first) {
            self.loadTask(json);
            if (!document.body.classList.contains("intro")) self.startTimer();
          } else self.showTask(json);
        } else {
          self.say("error", "Could not get the next task (HTTP " + res.status + (errorDetail(json) ? ": " + errorDetail(json) : "") + ").",
            res.status === 403 ? [] : [retry]);
        }
        if (first) self.ready();
      });
    }, function () {
      self.say("error", "Could not reach the server to get the next task.", [retry]);
      if (first) self.ready();
    });
  };

  /* Boots once the DOM is parsed and the page's kind has registered, whichever comes last
     (deferred scripts may arrive in any order of completion; they run in document order). */
  var booted = false;
  function tryBoot() {
    if (booted || document.readyState === "loading") return;
    var node = $("crowdset-data");
    if (!node) return;
    var data = JSON.parse(node.textContent);
    var kind = kinds[data.project.kind];
    if (!kind) return;
    booted = true;
    var app = new App(data, kind);
    window.crowdsetApp = app; // for debugging from the console
    app.boot();
  }

  /* Helpers kinds share: SVG building and pixel geometry. */
  var SVG_NS = "http://www.w3.org/2000/svg";
  function svg(tag, attrs, parent) {
    var node = document.createElementNS(SVG_NS, tag);
    if (attrs) Object.keys(attrs).forEach(function (k) { node.setAttribute(k, attrs[k]); });
    if (parent) parent.appendChild(node);
    return node;
  }
  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
  function polygonPoints(flat) {
    var out = [];
    for (var i = 0; i + 1 < flat.length; i += 2) out.push(flat[i] + "," + flat[i + 1]);
    return out.join(" ");
  }
  /* Draw a region (polygons when present, else the box) into parent; returns the group. */
  function region(parent, obj, cls) {
    var g = svg("g", { "class": cls || "" }, parent);
    var seg = Array.isArray(obj.segmentation) ? obj.segmentation.filter(function (p) { return Array.isArray(p) && p.length >= 6; }) : [];
    if (seg.length) {
      seg.forEach(function (poly) { svg("polygon", { points: polygonPoints(poly), "class": "shape" }, g); });
    } else if (Array.isArray(obj.bbox) && obj.bbox.length === 4) {
      svg("rect", { x: obj.bbox[0], y: obj.bbox[1], width: Math.max(1, obj.bbox[2]), height: Math.max(1, obj.bbox[3]), "class": "shape" }, g);
    }
    return g;
  }
  /* A scene: an <svg> with the image at its pixel size so overlays use image coordinates. */
  function scene(svgNode, image) {
    clear(svgNode);
    var w = Number(image && image.width) || 640;
    var h = Number(image && image.height) || 480;
    svgNode.setAttribute("viewBox", "0 0 " + w + " " + h);
    svgNode.setAttribute("preserveAspectRatio", "xMidYMid meet");
    var img = svg("image", { x: 0, y: 0, width: w, height: h, preserveAspectRatio: "none" }, svgNode);
    var href = mediaUrl(image && image.url);
    if (href) img.setAttribute("href", href);
    return { width: w, height: h, image: img };
  }

  window.Crowdset = {
    registerKind: registerKind, mediaUrl: mediaUrl, svg: svg, clear: clear, region: region, scene: scene,
    polygonPoints: polygonPoints, clone: clone,
  };
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", tryBoot);
  else tryBoot();
})();
