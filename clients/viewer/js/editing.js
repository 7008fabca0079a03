// Edits from the page: coalesced while a gizmo or a slider moves (at most one edit per
// target every COALESCE_MS, the latest value, and the final one on release), and an undo /
// redo history of whole gestures, each undone by the edits that restore what it changed.
const COALESCE_MS = 100;

export class Editor {
  // `on`: log(text), history(canUndo, canRedo), restore(edits) after an undo or redo sent them.
  constructor(stream, on) {
    this.stream = stream;
    this.on = on;
    this.undoStack = [];
    this.redoStack = [];
    this.coalescing = new Map(); // target key -> {edit, timer, lastSent}
    this.inFlight = 0;
  }

  // Sends `edit` for `key` now, or as the latest of a burst at the end of the window.
  live(key, edit) {
    const c = this.coalescing.get(key) || { edit: null, timer: null, lastSent: -Infinity };
    this.coalescing.set(key, c);
    const now = performance.now();
    if (now - c.lastSent >= COALESCE_MS && !c.timer) {
      c.lastSent = now;
      this.send([edit]);
      return;
    }
    c.edit = edit;
    if (!c.timer) {
      c.timer = setTimeout(() => {
        c.timer = null;
        if (c.edit) { c.lastSent = performance.now(); this.send([c.edit]); c.edit = null; }
      }, Math.max(0, COALESCE_MS - (now - c.lastSent)));
    }
  }

  // Ends a burst: its last value goes out now, and the gesture joins the history.
  commit(key, label, before, after) {
    const c = this.coalescing.get(key);
    if (c) {
      if (c.timer) clearTimeout(c.timer);
      this.coalescing.delete(key);
    }
    // A press that changed nothing sends nothing (unless live values went out: then the
    // final one puts things back exactly).
    const unchanged = JSON.stringify(before) === JSON.stringify(after);
    if (unchanged && !c) return;
    this.send(after);
    if (unchanged) return;
    this.undoStack.push({ label, before, after });
    if (this.undoStack.length > 200) this.undoStack.shift();
    this.redoStack = [];
    this.on.history(true, false);
  }

  // True while `key` has a value waiting to go out (the server's scene lags it).
  busy(key) { return this.coalescing.has(key) || this.inFlight > 0; }

  undo() { this.step(this.undoStack, this.redoStack, "before", "undo"); }
  redo() { this.step(this.redoStack, this.undoStack, "after", "redo"); }

  step(from, to, side, word) {
    const entry = from.pop();
    if (!entry) return;
    to.push(entry);
    this.send(entry[side]);
    this.on.restore(entry[side]);
    this.on.log(`${word}: ${entry.label}`);
    this.on.history(this.undoStack.length > 0, this.redoStack.length > 0);
  }

  send(edits) {
    if (!edits.length) return;
    const message = edits.length === 1 ? { type: "edit", edit: edits[0] } : { type: "edits", edits };
    this.inFlight++;
    this.stream.request(message)
      .then((ack) => this.on.log(`${describe(edits)}: epoch ${ack.epoch}`))
      .catch((e) => this.on.log(`${describe(edits)} refused: ${e.code || ""} ${e.message}`))
      .finally(() => { this.inFlight--; });
  }
}

function describe(edits) {
  const e = edits[0];
  const what = e.object !== undefined ? `object ${e.object}` : e.light !== undefined ? `light ${e.light}` : "";
  return `${e.edit} ${what}${edits.length > 1 ? ` (+${edits.length - 1})` : ""}`;
}
