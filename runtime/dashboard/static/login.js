// The login page: name and token (from `shopfloor pki login`), or a pairing link whose
// fragment holds both (#name:token: a fragment never reaches the server or its logs).
"use strict";

async function logIn(name, token) {
  const reply = await fetch("/api/login", {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ name, token }),
  });
  if (!reply.ok) {
    document.getElementById("error").textContent = (await reply.json()).error;
    return;
  }
  const next = new URLSearchParams(location.search).get("next") || "/";
  location.replace(next.startsWith("/") && !next.startsWith("//") ? next : "/");
}

document.getElementById("login").onsubmit = (e) => {
  e.preventDefault();
  logIn(document.getElementById("name").value, document.getElementById("token").value);
};
const paired = location.hash.slice(1);
if (paired.includes(":")) {
  history.replaceState(null, "", location.pathname + location.search);  // off the address bar
  const at = paired.indexOf(":");
  logIn(decodeURIComponent(paired.slice(0, at)), decodeURIComponent(paired.slice(at + 1)));
}
