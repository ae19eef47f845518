// A minimal Socket.IO client (Engine.IO 4 over a WebSocket, default namespace): enough for
// `message` events out and `echo` events in, with no script fetched from the internet.
// Frames: Engine.IO "0" open, "2" ping -> "3" pong, "4" + Socket.IO packet; Socket.IO "0" connect,
// "2" + JSON [event, data] an event.
export class SocketLink {
  constructor(onEvent, onStatus) {
    this.onEvent = onEvent;
    this.onStatus = onStatus;
    this.ready = false;
    this.connect();
  }

  connect() {
    const scheme = window.location.protocol === 'https:' ? 'wss' : 'ws';
    this.ws = new WebSocket(`${scheme}://${window.location.host}/socket.io/?EIO=4&transport=websocket`);
    this.ws.onmessage = (event) => this.handle(String(event.data));
    this.ws.onclose = () => {
      this.ready = false;
      this.onStatus('disconnected: retrying');
      setTimeout(() => this.connect(), 1000);
    };
  }

  handle(frame) {
    if (frame[0] === '0') {
      this.ws.send('40');
    } else if (frame === '2') {
      this.ws.send('3');
    } else if (frame.startsWith('40')) {
      this.ready = true;
      this.onStatus('connected');
    } else if (frame.startsWith('42')) {
      const [name, data] = JSON.parse(frame.slice(2));
      this.onEvent(name, data);
    }
  }

  send(data) {
    if (this.ready) {
      this.ws.send(`42${JSON.stringify(['message', data])}`);
    }
    return this.ready;
  }
}
