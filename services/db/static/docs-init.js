// Swagger UI's set-up for /docs, as a file: the page's Content-Security-Policy allows no inline script.
"use strict";
window.addEventListener("load", function () {
  var root = document.getElementById("swagger-ui");
  window.ui = SwaggerUIBundle({
    url: root.getAttribute("data-openapi-url"),
    dom_id: "#swagger-ui",
    deepLinking: true,
    presets: [SwaggerUIBundle.presets.apis],
    layout: "BaseLayout",
    validatorUrl: null, // the default validator badge is fetched from the internet
    persistAuthorization: false, // a token is never written to localStorage
    tryItOutEnabled: false,
  });
});
