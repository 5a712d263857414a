// The table from above, in world metres: walls, paddles, the true ball, level 3's belief
// (its mean and 2-sigma ellipse) and the paddle targets y* on the player's line.

const COLOURS = {
  floor: "#16331f",
  line: "#3c6b4a",
  paddle: "#d9d9d9",
  ball: "#ffffff",
  belief: "#ff9f1c",
  ystar3: "rgb(255, 60, 220)",
  ystar4: "#7cc4ff",
  crossing: "#b0b0b0",
};
const MARGIN_M = 0.05; // beyond the walls, so their lines and the marks stay in view

// A transform from world (x, y) to canvas pixels: y up, the table centred.
function frame(canvas, layout) {
  const s = Math.min(canvas.width / (2 * layout.half_x),
    canvas.height / (2 * (layout.half_y + MARGIN_M)));
  const cx = canvas.width / 2, cy = canvas.height / 2;
  return { s, px: (x) => cx + x * s, py: (y) => cy - y * s };
}

export function drawTable(canvas, snap) {
  const g = canvas.getContext("2d");
  const L = snap.layout;
  const f = frame(canvas, L);
  g.fillStyle = "#000";
  g.fillRect(0, 0, canvas.width, canvas.height);
  g.fillStyle = COLOURS.floor;
  g.fillRect(f.px(-L.half_x), f.py(L.half_y), 2 * L.half_x * f.s, 2 * L.half_y * f.s);
  g.strokeStyle = COLOURS.line;
  g.lineWidth = 2;
  for (const y of [-L.half_y, L.half_y]) line(g, f.px(-L.half_x), f.py(y), f.px(L.half_x), f.py(y));
  g.setLineDash([6, 6]);
  line(g, f.px(0), f.py(L.half_y), f.px(0), f.py(-L.half_y));
  g.setLineDash([]);

  const st = snap.state, p3 = snap.proprio, p4 = snap.intero;
  if (st) {
    for (const paddle of [st.player, st.opponent]) drawPaddle(g, f, L, paddle[0], paddle[1]);
  }
  const lineX = st ? st.player[0] + L.paddle_half_thickness : -1.3;
  if (p4) {
    // Level 4's target and its spread: a bar with whiskers at ± one standard deviation.
    g.strokeStyle = COLOURS.ystar4;
    g.lineWidth = 2;
    line(g, f.px(lineX) + 10, f.py(p4.y_star - p4.y_star_sd), f.px(lineX) + 10,
      f.py(p4.y_star + p4.y_star_sd));
    g.lineWidth = 4;
    line(g, f.px(lineX) + 2, f.py(p4.y_star), f.px(lineX) + 18, f.py(p4.y_star));
  }
  if (p3) {
    g.strokeStyle = COLOURS.ystar3;
    g.lineWidth = 4;
    line(g, f.px(lineX) - 14, f.py(p3.y_star), f.px(lineX) + 14, f.py(p3.y_star));
  }
  if (st && st.crossing_y !== null) {
    // A triangle behind the paddle, pointing at where the true ball will cross its line.
    const x = f.px(st.player[0] - L.paddle_half_thickness) - 3, y = f.py(st.crossing_y);
    g.fillStyle = COLOURS.crossing;
    g.strokeStyle = "#000";
    g.lineWidth = 1;
    g.beginPath();
    g.moveTo(x, y);
    g.lineTo(x - 11, y - 7);
    g.lineTo(x - 11, y + 7);
    g.closePath();
    g.fill();
    g.stroke();
  }
  if (st && st.in_play) {
    g.fillStyle = COLOURS.ball;
    g.beginPath();
    g.arc(f.px(st.ball[0]), f.py(st.ball[1]), Math.max(L.ball_radius * f.s, 3), 0, 2 * Math.PI);
    g.fill();
  }
  if (p3) {
    const e = p3.ellipse, bx = f.px(p3.ball[0]), by = f.py(p3.ball[1]);
    g.strokeStyle = COLOURS.belief;
    g.lineWidth = 2;
    g.beginPath();
    // The canvas's y points down: the world angle turns the other way.
    g.ellipse(bx, by, Math.max(e.rx * f.s, 1), Math.max(e.ry * f.s, 1), -e.angle, 0, 2 * Math.PI);
    g.stroke();
    g.beginPath();
    g.moveTo(bx - 5, by);
    g.lineTo(bx + 5, by);
    g.moveTo(bx, by - 5);
    g.lineTo(bx, by + 5);
    g.stroke();
  }
}

function drawPaddle(g, f, L, x, y) {
  g.fillStyle = COLOURS.paddle;
  g.fillRect(f.px(x - L.paddle_half_thickness), f.py(y + L.paddle_half_length),
    2 * L.paddle_half_thickness * f.s, 2 * L.paddle_half_length * f.s);
}

function line(g, x0, y0, x1, y1) {
  g.beginPath();
  g.moveTo(x0, y0);
  g.lineTo(x1, y1);
  g.stroke();
}

const fmt = (v, d = 2) => (v === null || v === undefined ? "–" : v.toFixed(d));

export function tableInfo(snap) {
  const parts = [];
  const st = snap.state, p3 = snap.proprio, p4 = snap.intero;
  if (st) {
    parts.push(`serve ${st.serve}${st.in_play ? "" : " (ball out of play)"}`,
      `ball (${fmt(st.ball[0])}, ${fmt(st.ball[1])}) m`);
  }
  if (p3) {
    const err = Math.hypot(p3.ball[0] - (st ? st.ball[0] : NaN), p3.ball[1] - (st ? st.ball[1] : NaN));
    parts.push(`level 3 ball (${fmt(p3.ball[0])}, ${fmt(p3.ball[1])}) m${Number.isFinite(err) ? `, off by ${fmt(err * 100, 1)} cm` : ""}`,
      `y* ${fmt(p3.y_star)} m (${p3.source})`);
  } else {
    parts.push("no level 3 belief");
  }
  if (p4) parts.push(`level 4 y* ${fmt(p4.y_star)} ± ${fmt(p4.y_star_sd)} m`);
  return parts.join(" · ");
}
