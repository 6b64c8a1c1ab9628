// Drive the live view with the npm client @foxglove/ws-protocol: subscribe to a camera's image
// and annotations and to /events, call the inject service once `frames` annotated frames came,
// and print one JSON line per thing seen (payloads base64, for the test to decode).
// Usage: node client.js URL CAMERA FRAMES REQUEST_JSON
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, camera, frames, request] = process.argv.slice(2);
const wanted = [`/cam/${camera}/image`, `/cam/${camera}/annotations`, "/events"];
// The server speaks foxglove.sdk.v1 only; this package's default constant is the older name.
const client = new FoxgloveClient({ ws: new WebSocket(url, ["foxglove.sdk.v1"]) });
const topicOf = new Map();
const services = new Map();
let annotated = 0;
let called = false;
const out = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");

client.on("advertise", (channels) => {
  for (const c of channels) {
    if (wanted.includes(c.topic)) topicOf.set(client.subscribe(c.id), c.topic);
  }
});
client.on("advertiseServices", (list) => list.forEach((s) => services.set(s.name, s.id)));
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const topic = topicOf.get(subscriptionId);
  const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  out({ kind: "message", topic, log_time: timestamp.toString(), data: bytes.toString("base64") });
  if (topic.endsWith("/annotations")) annotated += 1;
  if (!called && annotated >= Number(frames) && services.has("/netfusion/inject")) {
    called = true;
    client.sendServiceCallRequest({
      serviceId: services.get("/netfusion/inject"), callId: 1, encoding: "json",
      data: new TextEncoder().encode(request),
    });
  }
});
client.on("serviceCallResponse", ({ data }) => {
  out({ kind: "response", data: Buffer.from(data.buffer, data.byteOffset, data.byteLength).toString() });
});
client.on("serviceCallFailure", (f) => out({ kind: "failure", message: f.message }));
client.on("error", (e) => out({ kind: "error", message: String(e) }));
client.on("close", () => process.exit(0));
