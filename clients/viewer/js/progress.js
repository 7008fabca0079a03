// Progress as the server reports it with every state: converged or not, the estimated
// error with a sparkline over time, pending updates, and the rates of deltas and frames.
const $ = (id) => document.getElementById(id);
const HISTORY_SECONDS = 300;

export class Progress {
  constructor() {
    this.history = []; // [seconds, rms lux]
  }

  show(m, stream, view, lightmaps) {
    const e = m.estimate;
    const done = e.converged;
    $("converged").textContent = done ? "yes" : "no";
    $("converged").className = done ? "ok" : "busy";
    $("state").textContent = done ? "converged" : "updating";
    $("state").className = done ? "ok" : "busy";
    $("rms").textContent = `${e.rms_lux.toPrecision(3)} lx`;
    $("pending").textContent = e.pending_updates;
    $("flux").textContent = `${e.invalid_flux_lm.toPrecision(3)} lm (${(100 * e.relative).toFixed(2)} %)`;
    $("maxtile").textContent = `${e.max_tile_lux.toPrecision(3)} lx`;
    $("seq").textContent = `${m.seq} / ${m.epoch}`;
    const s = stream.stats;
    $("bytes").textContent = `${s.frames} frames, ${(s.bytes / 1048576).toFixed(1)} MiB`;
    $("gaps").textContent = `${s.skipped} / ${s.resyncs}`;
    this.rates(stream, view);
    const now = performance.now() / 1000;
    this.history.push([now, e.rms_lux]);
    while (this.history.length && this.history[0][0] < now - HISTORY_SECONDS) this.history.shift();
    this.sparkline();
  }

  rates(stream, view) {
    $("rate").textContent = stream.rate().toFixed(1);
    $("fps").textContent = view.fps().toFixed(0);
  }

  // RMS error on a log scale, newest at the right; zero (converged) sits on the floor.
  sparkline() {
    const c = $("sparkline"), g = c.getContext("2d");
    g.clearRect(0, 0, c.width, c.height);
    const h = this.history;
    if (h.length < 2) return;
    const t0 = h[0][0], t1 = Math.max(h[h.length - 1][0], t0 + 1e-3);
    const ys = h.map(([, y]) => Math.log10(Math.max(y, 1e-3)));
    const lo = Math.min(...ys), hi = Math.max(...ys, lo + 1);
    g.strokeStyle = "#f0c060";
    g.beginPath();
    h.forEach(([t], i) => {
      const x = 2 + ((t - t0) / (t1 - t0)) * (c.width - 4);
      const y = c.height - 3 - ((ys[i] - lo) / (hi - lo)) * (c.height - 14);
      if (i) g.lineTo(x, y); else g.moveTo(x, y);
    });
    g.stroke();
    g.fillStyle = "#999";
    g.font = "10px system-ui";
    g.fillText(`${Math.pow(10, hi).toPrecision(2)} lx`, 3, 10);
    g.fillText(`${h[h.length - 1][1].toPrecision(2)} lx now`, c.width - 70, 10);
  }
}
