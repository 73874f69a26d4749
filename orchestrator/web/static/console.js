// The fogcal console page: renders /api/state as pushed over /api/events (docs/web-console.md).
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const tokenMeta = document.querySelector('meta[name="fogcal-token"]');
const token = tokenMeta ? tokenMeta.content : null;
let stream = null;
let confirmedPrompt = null;

function el(id) { return document.getElementById(id); }

function svg(tag, attrs, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
  if (text !== undefined) node.textContent = text;
  return node;
}

function fmt(value, digits, unit) {
  if (value === null || value === undefined) return "n/a";
  return value.toFixed(digits) + (unit ? " " + unit : "");
}

function vector(values, digits) {
  if (!values) return "n/a";
  return values.map((v) => (v === null ? "null" : v.toPrecision(digits))).join(", ");
}

function hours(seconds) {
  if (seconds === null || seconds === undefined) return "";
  return seconds >= 3600 ? (seconds / 3600).toFixed(1) + " h" : Math.round(seconds / 60) + " min";
}

// The fixture on the table, the face to put up on top, and the axis arrow pointing up or down.
function drawPose(pose) {
  const sign = pose[0] === "-" ? "−" : "+";
  const axis = pose.slice(1);
  const up = sign === "+";
  const root = svg("svg", { viewBox: "0 0 460 330", role: "img", "aria-label": `face ${sign}${axis} up` });
  root.appendChild(svg("rect", { x: 20, y: 285, width: 420, height: 22, fill: "#7f8c8d" }));
  root.appendChild(svg("text", { x: 230, y: 301, "text-anchor": "middle", fill: "white", "font-size": 15 },
    "rate table"));
  // Front, side and top faces of the box (an isometric sketch).
  root.appendChild(svg("polygon", { points: "110,150 290,150 290,285 110,285", fill: "#d6dbdf",
    stroke: "#1b2631", "stroke-width": 3 }));
  root.appendChild(svg("polygon", { points: "290,150 360,105 360,240 290,285", fill: "#aab7b8",
    stroke: "#1b2631", "stroke-width": 3 }));
  root.appendChild(svg("polygon", { points: "110,150 180,105 360,105 290,150", fill: "#f4d03f",
    stroke: "#1b2631", "stroke-width": 3 }));
  root.appendChild(svg("text", { x: 262, y: 139, "text-anchor": "middle", "font-size": 30,
    "font-weight": 700, fill: "#1b2631" }, `${sign}${axis} up`));
  root.appendChild(svg("text", { x: 200, y: 272, "text-anchor": "middle", "font-size": 15,
    fill: "#1b2631" }, "fixture with the IMU"));
  // The IMU's axis arrow, left of the label: up out of the top face, or down into the table.
  const arrow = up
    ? { line: "M160,250 L160,40", head: "144,48 160,14 176,48" }
    : { line: "M160,20 L160,226", head: "144,218 160,252 176,218" };
  root.appendChild(svg("path", { d: arrow.line, stroke: "#c0392b", "stroke-width": 9, fill: "none" }));
  root.appendChild(svg("polygon", { points: arrow.head, fill: "#c0392b" }));
  root.appendChild(svg("text", { x: 182, y: up ? 40 : 62, "font-size": 22, "font-weight": 700,
    fill: "#c0392b" }, `${axis} arrow points ${up ? "UP" : "DOWN"}`));
  return root;
}

function plot(target, t, series, colours) {
  const box = el(target);
  box.replaceChildren();
  const values = series.flat().filter((v) => v !== null);
  if (t.length < 2 || values.length === 0) {
    box.appendChild(svg("text", { x: 300, y: 85, "text-anchor": "middle", fill: "#566573" }, "no data yet"));
    return;
  }
  let lo = Math.min(...values);
  let hi = Math.max(...values);
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  const t0 = Math.min(...t);
  const span = Math.max(-t0, 1);
  const x = (s) => 50 + (550 * (s - t0)) / span;
  const y = (v) => 145 - (130 * (v - lo)) / (hi - lo);
  box.appendChild(svg("text", { x: 4, y: 20, "font-size": 12, fill: "#566573" }, hi.toPrecision(4)));
  box.appendChild(svg("text", { x: 4, y: 148, "font-size": 12, fill: "#566573" }, lo.toPrecision(4)));
  series.forEach((values, k) => {
    const points = [];
    values.forEach((v, i) => { if (v !== null) points.push(`${x(t[i]).toFixed(1)},${y(v).toFixed(1)}`); });
    box.appendChild(svg("polyline", { points: points.join(" "), fill: "none", stroke: colours[k],
      "stroke-width": 2 }));
  });
}

function renderPrompt(state) {
  const box = el("prompt");
  const prompt = state.prompt;
  const button = el("confirm-pose");
  const result = el("prompt-result");
  const awaiting = Boolean(prompt && prompt.awaiting && state.control.live);
  box.classList.toggle("awaiting", awaiting);
  if (awaiting) {
    if (box.getAttribute("data-prompt-id") !== prompt.id) {
      box.setAttribute("data-pose", prompt.pose);
      box.setAttribute("data-prompt-id", prompt.id);
      el("prompt-drawing").replaceChildren(drawPose(prompt.pose));
      button.disabled = false;
    }
    const sign = prompt.pose[0] === "-" ? "−" : "+";
    const axis = prompt.pose.slice(1);
    el("prompt-title").textContent = `Flip the fixture: face ${sign}${axis} up`;
    el("prompt-reason").textContent = prompt.reason || "";
    el("prompt-instructions").textContent =
      `Point ${prompt.point} (${prompt.setpoint_c} °C)` +
      (prompt.previous_pose ? `, now in ${prompt.previous_pose}` : "") +
      `. The table is stopped and disabled. Put the ${axis} arrow ${sign === "+" ? "UP (away from the table)" : "DOWN (into the table)"}, close the chamber, then confirm.`;
    button.hidden = false;
    button.disabled = confirmedPrompt === prompt.id;
    result.textContent = "";
    result.className = "";
    return;
  }
  box.removeAttribute("data-pose");
  box.removeAttribute("data-prompt-id");
  button.hidden = true;
  el("prompt-drawing").replaceChildren();
  el("prompt-instructions").textContent = "";
  el("prompt-reason").textContent = "";
  if (prompt && prompt.answer) {
    const a = prompt.answer;
    el("prompt-title").textContent = `Last flip: ${prompt.pose}`;
    if (a.accepted) {
      result.textContent = `After the flip the accelerometers see ${a.pose_detected}: right.`;
      result.className = "right";
    } else {
      result.textContent = `WRONG POSE: the accelerometers see ${a.pose_detected || "no clear pose"}, not ${prompt.pose}.`;
      result.className = "wrong";
    }
  } else if (prompt) {
    el("prompt-title").textContent = `Flip to ${prompt.pose} asked (answered by the station's operator)`;
    result.textContent = "";
  } else {
    el("prompt-title").textContent = "No flip awaited.";
    result.textContent = "";
  }
}

function render(state) {
  const p = state.progress;
  el("campaign-name").textContent =
    `${state.campaign.procedure} · ${state.campaign.station}${state.campaign.dry_run ? " · DRY-RUN" : ""}`;
  el("progress").textContent = p.text;
  el("phase").textContent = p.step ? `${p.step} — ${p.phase}` : `next: ${p.next_step || "none"} (${p.phase})`;
  el("eta").textContent = p.eta_s ? `about ${hours(p.eta_s)} of lab time left` : "";
  const c = state.chamber;
  el("state-chamber").textContent = c
    ? `air ${fmt(c.air_c, 2, "°C")}, set point ${fmt(c.setpoint_c, 2, "°C")}, ${c.mode}${c.alarm ? ", ALARM " + c.alarm : ""}`
    : "—";
  const t = state.table;
  el("state-table").textContent = t
    ? `${fmt(t.rate_dps, 3, "°/s")}, angle ${fmt(t.angle_deg, 1, "°")}, ${t.enabled ? "enabled" : "disabled"}${t.fault ? ", FAULT " + t.fault : ""}`
    : "—";
  el("state-imu").textContent = state.imu ? `temperature ${fmt(state.imu.temperature_c, 2, "°C")}` : "—";
  if (state.trend) {
    plot("trend-temp", state.trend.t_s, [state.trend.air_c, state.trend.imu_c], ["#2e86c1", "#c0392b"]);
    plot("trend-rate", state.trend.t_s, [state.trend.rate_dps], ["#1e8449"]);
  }
  renderPrompt(state);
  const control = state.control;
  const live = control.live && control.can_control && !state.final;
  el("pause").disabled = !live || Boolean(control.paused || control.pausing || control.stopping);
  el("resume").disabled = !live || !control.paused;
  el("stop").disabled = !live || Boolean(control.stopping);
  el("control-state").textContent = !control.live
    ? "read-only view (fogcal serve)"
    : control.stopping || (control.paused ? `PAUSED: ${control.paused}` : control.pausing ? "pausing…" : "");
  const body = el("points").tBodies[0];
  body.replaceChildren();
  for (const point of state.points) {
    const row = body.insertRow();
    const cells = [
      String(point.index), fmt(point.setpoint_c, 1, "°C"), fmt(point.imu_temperature_c, 2, "°C"),
      point.pass ? "pass" : "FAIL " + point.failed.join(", "),
      vector(point.gyro_bias_dph, 3), vector(point.gyro_scale_factor_ppm, 3), vector(point.accel_bias_ug, 3),
    ];
    cells.forEach((text, k) => {
      const cell = row.insertCell();
      cell.textContent = text;
      if (k === 3 && !point.pass) cell.className = "fail";
    });
  }
  const ended = el("ended");
  const endText = state.ended ? state.ended.text : state.complete ? "campaign complete" : null;
  ended.hidden = endText === null;
  ended.replaceChildren();
  if (endText !== null) {
    ended.append(endText);
    if (state.report) {
      const link = document.createElement("a");
      link.href = state.report;
      link.textContent = "the report";
      ended.append(" — ", link);
    }
  }
  const messages = el("messages");
  messages.replaceChildren();
  for (const text of state.messages) {
    const item = document.createElement("li");
    item.textContent = text;
    messages.appendChild(item);
  }
}

async function post(path) {
  const headers = { "X-Fogcal-Control": "1" };
  if (token) headers.Authorization = `Bearer ${token}`;
  const response = await fetch(path, { method: "POST", headers, credentials: "same-origin" });
  const answer = await response.json();
  if (!answer.ok) el("control-state").textContent = answer.error;
  return answer.ok;
}

function control(action, question) {
  el(action).addEventListener("click", () => {
    if (window.confirm(question)) post(`/api/${action}`);
  });
}

function connect() {
  stream = new EventSource("/api/events");
  stream.addEventListener("open", () => { el("connection").textContent = "live"; });
  stream.addEventListener("state", (event) => render(JSON.parse(event.data)));
  stream.addEventListener("end", () => {
    // The campaign ended: the server sends no more, and a closed stream leaves no error behind.
    stream.close();
    el("connection").textContent = "ended";
  });
  stream.addEventListener("error", () => { el("connection").textContent = "reconnecting…"; });
}

document.addEventListener("DOMContentLoaded", () => {
  el("confirm-pose").addEventListener("click", async () => {
    const id = el("prompt").getAttribute("data-prompt-id");
    if (!id) return;
    confirmedPrompt = id;
    el("confirm-pose").disabled = true;
    await post(`/api/prompts/${encodeURIComponent(id)}/confirm`);
  });
  control("pause", "Pause the campaign? The table stops and the chamber goes to its safe state.");
  control("resume", "Resume the campaign?");
  control("stop", "Stop the campaign? It can be resumed later with fogcal resume.");
  connect();
});
