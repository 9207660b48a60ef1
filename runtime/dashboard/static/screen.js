// The worker screen: the one current order, and Finish / Repeat / Problem.
"use strict";

let screen = null;

function show(s) {
  screen = s;
  const order = s.order;
  document.getElementById("who").textContent = s.agent;
  document.getElementById("number").textContent = order ? `Order ${order.number}` : "";
  const text = document.getElementById("order");
  text.textContent = order ? order.text : s.stopped ? "This screen is stopped." : "No order now. Wait for the next one.";
  text.className = order ? "current" : "idle";
  if (order && order.repeats) {  // Repeat: the same order, flashed so the eye catches it
    text.classList.remove("flash"); void text.offsetWidth; text.classList.add("flash");
  }
  document.getElementById("said").textContent = s.said || "";
  document.querySelectorAll("footer button, #reason").forEach((b) => { b.disabled = !order; });
}

async function answer(word) {
  if (!screen?.order) return;
  const body = { answer: word, action_id: screen.order.action_id };
  if (word === "problem") body.reason = document.getElementById("reason").value;
  const reply = await fetch("/api/answer", {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
  });
  if (!reply.ok) document.getElementById("said").textContent = (await reply.json()).error;
  else if (word === "problem") document.getElementById("reason").value = "";
}

document.querySelectorAll("footer button").forEach((b) => { b.onclick = () => answer(b.dataset.answer); });

const source = new EventSource("/api/stream");
source.addEventListener("screen", (e) => {
  document.getElementById("link").textContent = "";
  show(JSON.parse(e.data));
});
source.onerror = () => { document.getElementById("link").textContent = "No connection to the agent: retrying…"; };
