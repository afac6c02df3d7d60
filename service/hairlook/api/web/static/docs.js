// The API reference page (/docs): Swagger UI on this service's OpenAPI document. A bearer token entered in
// "Authorize" stays in this origin's storage, as the artist page's does.
"use strict";
window.addEventListener("load", () => {
  window.ui = SwaggerUIBundle({
    url: "/openapi.json",
    dom_id: "#swagger-ui",
    deepLinking: true,
    persistAuthorization: true,
    presets: [SwaggerUIBundle.presets.apis],
    layout: "BaseLayout",
  });
});
