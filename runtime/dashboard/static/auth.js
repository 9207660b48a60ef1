// The session's CSRF token (a cookie the login set), for the header of every POST.
"use strict";

function csrfHeaders() {
  const found = document.cookie.split("; ").find((c) => c.startsWith("shopfloor_csrf="));
  return found ? { "X-CSRF-Token": decodeURIComponent(found.split("=")[1]) } : {};
}
