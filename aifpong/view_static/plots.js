// Time plots of the last window of sim time: each series a list of [t, value] points
// (value null: a gap), drawn against t - now, with the y axis fitted to what is shown.

const PAD = { left: 58, right: 10, top: 20, bottom: 20 }; // the legend sits in the top pad

// Symmetric log: sign(v) log10(1 + |v|), for free energies that span decades and signs.
export const symlog = {
  to: (v) => Math.sign(v) * Math.log10(1 + Math.abs(v)),
  from: (u) => Math.sign(u) * (10 ** Math.abs(u) - 1),
};
export const linear = { to: (v) => v, from: (u) => u };

// floor: a value the y axis always reaches (0 for errors), or null.
export function drawPlot(canvas, window, series, scale = linear, unit = "", floor = null) {
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height;
  g.clearRect(0, 0, W, H);
  g.font = "11px system-ui, sans-serif";
  if (!window) {
    label(g, "waiting for data", PAD.left + 4, H / 2, "#8a9099");
    return;
  }
  const values = series.flatMap((s) => s.points.map((p) => p[1]).filter((v) => v !== null));
  if (!values.length) {
    axes(g, W, H);
    label(g, "nothing in the window", PAD.left + 8, H / 2, "#8a9099");
    legend(g, series);
    return;
  }
  if (floor !== null) values.push(floor);
  let lo = Math.min(...values.map(scale.to)), hi = Math.max(...values.map(scale.to));
  if (hi - lo < 1e-6) { lo -= 0.5; hi += 0.5; }
  const span = window.t1 - window.t0;
  const x = (t) => PAD.left + ((t - window.t0) / span) * (W - PAD.left - PAD.right);
  const y = (v) => H - PAD.bottom - ((scale.to(v) - lo) / (hi - lo)) * (H - PAD.top - PAD.bottom);
  axes(g, W, H);
  g.fillStyle = "#8a9099";
  g.textAlign = "right";
  g.fillText(tick(scale.from(hi)) + unit, PAD.left - 4, PAD.top + 8);
  g.fillText(tick(scale.from(lo)) + unit, PAD.left - 4, H - PAD.bottom);
  if (lo < 0 && hi > 0) {
    g.strokeStyle = "#2f343c";
    g.beginPath();
    g.moveTo(PAD.left, y(0));
    g.lineTo(W - PAD.right, y(0));
    g.stroke();
  }
  g.textAlign = "left";
  g.fillText(`${(-span).toFixed(0)} s`, PAD.left, H - 5);
  g.textAlign = "right";
  g.fillText("now", W - PAD.right, H - 5);
  g.textAlign = "left";
  for (const s of series) {
    g.strokeStyle = s.colour;
    g.lineWidth = 1.5;
    g.beginPath();
    let pen = false;
    for (const [t, v] of s.points) {
      if (v === null) { pen = false; continue; }
      if (pen) g.lineTo(x(t), y(v)); else g.moveTo(x(t), y(v));
      pen = true;
    }
    g.stroke();
  }
  legend(g, series);
}

function axes(g, W, H) {
  g.strokeStyle = "#3a3f47";
  g.lineWidth = 1;
  g.strokeRect(PAD.left, PAD.top, W - PAD.left - PAD.right, H - PAD.top - PAD.bottom);
}

function legend(g, series) {
  let x = PAD.left + 6;
  for (const s of series) {
    const last = s.points.length ? s.points[s.points.length - 1][1] : null;
    const text = `${s.label}${last === null ? "" : ` ${tick(last)}`}`;
    label(g, text, x, PAD.top - 6, s.colour);
    x += g.measureText(text).width + 14;
  }
}

function label(g, text, x, y, colour) {
  g.fillStyle = colour;
  g.textAlign = "left";
  g.fillText(text, x, y);
}

function tick(v) {
  const a = Math.abs(v);
  if (a >= 1e4 || (a > 0 && a < 1e-2)) return v.toExponential(1);
  return v.toFixed(a >= 100 ? 0 : 2);
}
