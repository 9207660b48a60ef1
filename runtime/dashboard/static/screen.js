// The worker screen: the one current order, and Finish / Repeat / Problem.
"use strict";

let screen = null;
const SHIFT_DONE = "No more orders: the run has ended. The shift's work here is done.";

function show(s) {
  screen = s;
  if (s.order) s.order.seen = performance.now();  // left_s counts from here: no clock skew
  const order = s.order;
  document.getElementById("who").textContent = s.agent;
  document.getElementById("number").textContent = order ? `Order ${order.number}` : "";
  countdown();
  const text = document.getElementById("order");
  text.textContent = order ? order.text : s.stopped ? SHIFT_DONE : "No order now. Wait for the next one.";
  text.className = order ? "current" : s.stopped ? "done" : "idle";
  if (order && order.repeats) {  // Repeat: the same order, flashed so the eye catches it
    text.classList.remove("flash"); void text.offsetWidth; text.classList.add("flash");
  }
  document.getElementById("said").textContent = s.said || "";
  document.querySelectorAll("footer button, #reason").forEach((b) => { b.disabled = !order; });
}

async function answer(word) {
  if (!screen?.order) return;
  const body = { answer: word, order: screen.order.nonce };
  if (word === "problem") body.reason = document.getElementById("reason").value;
  const reply = await fetch("/api/answer", {
    method: "POST", headers: { "Content-Type": "application/json", ...csrfHeaders() },
    body: JSON.stringify(body),
  });
  if (!reply.ok) document.getElementById("said").textContent = (await reply.json()).error;
  else if (word === "problem") document.getElementById("reason").value = "";
}

// The time left to answer, counted down on the page (the server's figure, then this clock).
function countdown() {
  const order = screen?.order;
  const left = order ? Math.max(0, Math.round(order.left_s - (performance.now() - order.seen) / 1000)) : null;
  document.getElementById("left").textContent = order ? `${left} s left to answer` : "";
}
setInterval(countdown, 1000);

document.querySelectorAll("footer button").forEach((b) => { b.onclick = () => answer(b.dataset.answer); });

const source = new EventSource("/api/stream");
source.addEventListener("screen", (e) => {
  document.getElementById("link").textContent = "";
  show(JSON.parse(e.data));
});
// Once the agent said it stopped (the run is over), its server going away is expected:
// the screen keeps saying the work is done instead of a red "no connection".
source.onerror = () => {
  document.getElementById("link").textContent = screen?.stopped ? "" : "No connection to the agent: retrying…";
};
