// The text panels: score and hit rate, each service's state and rates (the monitor's
// table), the time and the dropped-message count.

const fmt = (v, d = 1) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

export function showGame(game) {
  const score = game.score;
  text("score-player", score ? score.player : "–");
  text("score-opponent", score ? score.opponent : "–");
  text("hit-rate", fmt(game.hit_rate, 2));
  text("hits", game.hits === null || game.hits === undefined ? ""
    : `(${game.hits} hits, ${game.misses} misses)`);
}

export function showServices(services, mode) {
  const body = document.querySelector("#services tbody");
  const rows = [];
  for (const [name, svc] of Object.entries(services)) {
    const topics = svc.topics.length ? svc.topics : [null];
    topics.forEach((topic, i) => {
      const tr = document.createElement("tr");
      tr.dataset.service = name;
      if (i === 0) tr.className = "first";
      const head = i === 0
        ? [[name, "name"], [svc.state, "state"], [fmt(svc.rate_hz), "rate_hz"]]
        : [["", ""], ["", ""], ["", ""]];
      const tail = topic
        ? [[topic.topic, "topic"], [topic.dir, "dir"], [fmt(topic.rate_hz), "topic_hz"],
          [topic.drops, "drops"], [topic.bad, "bad"], [topic.late, "late"]]
        : [["", ""], ["", ""], ["", ""], ["", ""], ["", ""], ["", ""]];
      for (const [value, field] of [...head, ...tail]) {
        const td = document.createElement("td");
        td.textContent = value;
        if (field) td.dataset.field = field;
        if (field === "state") td.className = svc.state.replace(" ", "-");
        tr.appendChild(td);
      }
      if (topic) tr.dataset.topic = topic.topic;
      rows.push(tr);
    });
  }
  if (!rows.length) {
    const tr = document.createElement("tr");
    const td = document.createElement("td");
    td.colSpan = 9;
    td.textContent = mode === "recording" ? "no service stats in this recording" : "no service heard yet";
    tr.appendChild(td);
    rows.push(tr);
  }
  body.replaceChildren(...rows);
  text("services-note", mode === "recording"
    ? "their newest stats in the recording at this time"
    : "as aifpong monitor shows them");
}

export function showTime(snap) {
  const el = document.getElementById("time");
  el.dataset.t = snap.t === null ? "" : String(snap.t);
  if (snap.t === null) {
    el.textContent = "waiting for the bus…";
  } else if (snap.playback) {
    const p = snap.playback;
    el.textContent = `t = ${snap.t.toFixed(2)} s (${(snap.t - p.start).toFixed(2)} of ${(p.end - p.start).toFixed(2)} s)`;
  } else {
    el.textContent = `live · t = ${snap.t.toFixed(2)} s`;
  }
}

export function showDropped(snap) {
  const el = document.getElementById("dropped");
  el.dataset.total = String(snap.dropped_total);
  const detail = Object.entries(snap.dropped).map(([k, n]) => `${k} ${n}`).join(", ");
  el.textContent = `dropped: ${snap.dropped_total}${detail ? ` (${detail})` : ""}`;
  el.classList.toggle("some", snap.dropped_total > 0);
}

export function showStatus(textValue, ok) {
  const el = document.getElementById("status");
  el.textContent = textValue;
  el.className = `status ${ok ? "ok" : "bad"}`;
}

function text(id, value) {
  document.getElementById(id).textContent = value;
}
