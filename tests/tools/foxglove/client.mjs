// A Foxglove WebSocket client driven by the system tests (tests/tests/foxglove.rs): npm's
// @foxglove/ws-protocol FoxgloveClient over `ws`, subprotocol foxglove.websocket.v1, as Lichtblick
// and PlotJuggler's bridge connect.
//
// usage: node client.mjs URL
// It prints one JSON line per thing it learns ({"serverInfo"}, {"advertise"}, {"services"},
// {"status"}, {"parameterValues"}, {"response"}, {"failure"}, {"report"}) and takes one JSON
// command a line on stdin: subscribe, get, set, call, report, close.

import { createInterface } from "node:readline";
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const url = process.argv[2];
const print = (value) =>
  process.stdout.write(JSON.stringify(value, (_, v) => (typeof v === "bigint" ? v.toString() : v)) + "\n");

const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
ws.on("unexpected-response", (_req, res) => {
  let body = "";
  res.on("data", (chunk) => (body += chunk));
  res.on("end", () => {
    print({ refused: res.statusCode, body });
    process.exit(0);
  });
});
const client = new FoxgloveClient({ ws });
const channels = new Map(); // channel id -> channel
const byTopic = new Map(); // topic -> channel
const subscriptions = new Map(); // subscription id -> channel
const services = new Map(); // name -> service
const received = new Map(); // topic -> {count, seq, t_s, log_time_ns, bad}
let callId = 0;
const decoder = new TextDecoder();

// Each sample must carry every property the advertised JSON Schema requires, as a number.
function violates(channel, message) {
  const schema = JSON.parse(channel.schema);
  for (const name of schema.required ?? []) {
    if (typeof message[name] !== "number") return `${name} is ${typeof message[name]}`;
  }
  return null;
}

client.on("open", () => print({ open: true, protocol: ws.protocol }));
client.on("error", (error) => print({ error: String(error) }));
client.on("close", (event) => print({ closed: event?.code ?? true }));
let replay = false;
client.on("serverInfo", (info) => {
  replay = info.metadata?.mode === "replay";
  print({ serverInfo: info });
});
client.on("status", (status) => print({ status }));
client.on("advertise", (list) => {
  for (const channel of list) {
    channels.set(channel.id, channel);
    byTopic.set(channel.topic, channel);
  }
  print({ advertise: list.map((c) => ({ id: c.id, topic: c.topic, schemaName: c.schemaName, encoding: c.encoding })) });
  if (replay) takeCommands();
});
client.on("advertiseServices", (list) => {
  for (const service of list) services.set(service.name, service);
  print({ services: list.map((s) => s.name) });
  takeCommands();
});
client.on("parameterValues", (event) => print({ parameterValues: event.parameters, id: event.id ?? null }));
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const channel = subscriptions.get(subscriptionId);
  if (!channel) return;
  const entry =
    received.get(channel.topic) ?? { count: 0, seq: [], t_s: [], log_time_ns: [], bad: [], last: null };
  received.set(channel.topic, entry);
  entry.count += 1;
  const message = JSON.parse(decoder.decode(data));
  entry.last = message;
  if (channel.schemaName === "muscle_lab.Sample") {
    entry.seq.push(message.seq);
    entry.t_s.push(message.t_s);
    entry.log_time_ns.push(timestamp.toString());
    const problem = violates(channel, message);
    if (problem && entry.bad.length < 5) entry.bad.push(problem);
  }
});
client.on("serviceCallResponse", ({ serviceId, callId: id, encoding, data }) =>
  print({ response: JSON.parse(decoder.decode(data)), serviceId, callId: id, encoding }),
);
client.on("serviceCallFailure", (failure) => print({ failure: failure.message, serviceId: failure.serviceId }));

// Commands are read once the server has said what it offers (a live rig advertises its services
// after its channels; a replay has none).
let reading = false;
function takeCommands() {
  if (reading) return;
  reading = true;
  createInterface({ input: process.stdin }).on("line", run);
}

function run(line) {
  const command = JSON.parse(line);
  switch (command.do) {
    case "subscribe":
      for (const topic of command.topics) {
        const channel = byTopic.get(topic);
        if (!channel) {
          print({ error: `no channel ${topic}` });
          continue;
        }
        subscriptions.set(client.subscribe(channel.id), channel);
      }
      print({ subscribed: command.topics });
      break;
    case "get":
      client.getParameters(command.names ?? [], command.id);
      break;
    case "watch":
      client.subscribeParameterUpdates(command.names);
      print({ watching: command.names });
      break;
    case "set":
      client.setParameters(command.parameters, command.id);
      break;
    case "call": {
      const service = services.get(command.service);
      if (!service) {
        print({ error: `no service ${command.service}` });
        break;
      }
      callId += 1;
      const data = new TextEncoder().encode(JSON.stringify(command.request ?? {}));
      client.sendServiceCallRequest({ serviceId: service.id, callId, encoding: "json", data });
      break;
    }
    case "report":
      print({ report: Object.fromEntries(received) });
      break;
    case "close":
      client.close();
      process.exit(0);
  }
}
