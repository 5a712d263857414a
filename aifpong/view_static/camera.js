// The camera panel: the frame (nearest neighbour, the retina's pixels stay pixels), level
// 2's q(B) as a heat map over it, the fixated block outlined and the gaze as a cross.
// Everything arrives in image pixels (continuous row, col): only a scale is applied here.

const BLOCK = "rgb(60, 230, 90)";
const GAZE = "rgb(40, 220, 255)";
const GAZE_ARM_PX = 6; // image pixels, as the video draws it
const GAZE_GAP_PX = 1.5;

const heatCanvas = document.createElement("canvas");

// q(B) per cell (0..255 on the log scale the server applied) as an RGBA image of the grid:
// colour from the low to the high end, opacity growing with it.
function heatImage(sensory, layout) {
  const [rows, cols] = sensory.grid;
  heatCanvas.width = cols;
  heatCanvas.height = rows;
  const g = heatCanvas.getContext("2d");
  const img = g.createImageData(cols, rows);
  const lo = layout.heat_low, hi = layout.heat_high;
  sensory.heat.forEach((level, i) => {
    const v = level / 255;
    img.data[4 * i] = lo[0] + v * (hi[0] - lo[0]);
    img.data[4 * i + 1] = lo[1] + v * (hi[1] - lo[1]);
    img.data[4 * i + 2] = lo[2] + v * (hi[2] - lo[2]);
    img.data[4 * i + 3] = 255 * layout.heat_alpha * v;
  });
  g.putImageData(img, 0, 0);
  return heatCanvas;
}

export function drawCamera(canvas, bitmap, snap) {
  const g = canvas.getContext("2d");
  const [height, width] = snap.layout.image;
  const s = canvas.width / width;
  g.imageSmoothingEnabled = false;
  g.fillStyle = "#000";
  g.fillRect(0, 0, canvas.width, canvas.height);
  if (bitmap) g.drawImage(bitmap, 0, 0, width * s, height * s);
  const sensory = snap.frame_sensory;
  if (sensory) {
    // "lighten": the heat tints the dark table, and the white ball shows through it.
    g.globalCompositeOperation = "lighten";
    g.drawImage(heatImage(sensory, snap.layout), 0, 0, width * s, height * s);
    g.globalCompositeOperation = "source-over";
    const [r0, c0, r1, c1] = sensory.block;
    g.strokeStyle = BLOCK;
    g.lineWidth = 2;
    g.strokeRect(c0 * s - 1, r0 * s - 1, (c1 - c0) * s + 2, (r1 - r0) * s + 2);
  }
  if (snap.frame) drawGaze(g, snap.frame.gaze, s);
}

function drawGaze(g, [row, col], s) {
  const x = col * s, y = row * s, arm = GAZE_ARM_PX * s, gap = GAZE_GAP_PX * s;
  g.strokeStyle = GAZE;
  g.lineWidth = 2;
  g.beginPath();
  for (const [dx, dy] of [[1, 0], [-1, 0], [0, 1], [0, -1]]) {
    g.moveTo(x + dx * gap, y + dy * gap);
    g.lineTo(x + dx * arm, y + dy * arm);
  }
  g.stroke();
}

export function cameraInfo(snap) {
  const parts = [];
  if (snap.frame) parts.push(`frame t ${snap.frame.t.toFixed(2)} s, acuity h=${snap.frame.acuity}`);
  if (snap.frame_sensory) {
    const s = snap.frame_sensory;
    parts.push(`fixation acuity h=${s.acuity}`, `q(B) max ${s.q_max.toPrecision(2)}`,
      `p(ball in sample) ${s.p_ball.toFixed(2)}`);
  } else {
    parts.push("no level 2 belief (sensory not running?)");
  }
  return parts.join(" · ");
}
