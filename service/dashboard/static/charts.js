// Small line charts on a 2D canvas: one per latency stage, p50 and p99 over time.
"use strict";

class LatencyChart {
  constructor(parent, title, keepS = 60) {
    this.title = title;
    this.keepMs = keepS * 1000;
    this.points = []; // {t, p50, p99}
    this.canvas = document.createElement("canvas");
    this.canvas.width = 520;
    this.canvas.height = 90;
    this.canvas.className = "chart";
    this.canvas.dataset.stage = title;
    parent.appendChild(this.canvas);
  }

  push(tMs, p50, p99) {
    if (p50 === null || p99 === null) return;
    this.points.push({ t: tMs, p50, p99 });
    while (this.points.length && tMs - this.points[0].t > this.keepMs) this.points.shift();
    this.canvas.dataset.points = String(this.points.length);
    this.draw(tMs);
  }

  draw(nowMs) {
    const c = this.canvas.getContext("2d");
    const w = this.canvas.width, h = this.canvas.height, pad = 18;
    c.clearRect(0, 0, w, h);
    c.fillStyle = "#101216";
    c.fillRect(0, 0, w, h);
    const top = Math.max(1, ...this.points.map((p) => p.p99)) * 1.1;
    const x = (t) => pad + ((t - (nowMs - this.keepMs)) / this.keepMs) * (w - 2 * pad);
    const y = (v) => h - pad - (v / top) * (h - 2 * pad);
    const line = (key, color) => {
      c.strokeStyle = color;
      c.lineWidth = 1.5;
      c.beginPath();
      this.points.forEach((p, i) => (i ? c.lineTo(x(p.t), y(p[key])) : c.moveTo(x(p.t), y(p[key]))));
      c.stroke();
    };
    line("p99", "#ef8354");
    line("p50", "#4fc3f7");
    c.fillStyle = "#c0c4cc";
    c.font = "11px sans-serif";
    c.fillText(`${this.title}  (max ${top.toFixed(1)} ms; blue p50, orange p99)`, pad, 12);
  }
}

window.LatencyChart = LatencyChart;
