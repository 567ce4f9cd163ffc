"""The MQTT link (paho-mqtt 2.x): connect in the background, reconnect forever, resubscribe and
re-announce after every (re)connect, and a last will set before the first connect.

Only this module imports paho. Callbacks run on paho's network thread: `on_message` must be
quick (the bridge only parses and queues); an exception in it is logged, never kills the thread.
MQTT 3.1.1 (what VDA 5050 2.x is specified on), clean sessions: the subscriptions are made again
on every connect, so a broker restarted without persistence is served as soon as it is back.
"""

from __future__ import annotations

import logging
import ssl
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from schemas.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}


@dataclass(frozen=True)
class Will:
    topic: str
    payload: bytes
    qos: int = 1
    retain: bool = True


@dataclass(frozen=True)
class MqttSettings:
    """Where the broker is and how to authenticate; TLS when `tls` (mqtts://)."""

    host: str
    port: int
    tls: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    username: str | None = None
    password: str | None = None
    keepalive_s: int = 15
    reconnect_min_s: float = 0.2
    reconnect_max_s: float = 5.0

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    @classmethod
    def from_url(cls, url: str, *, base_dir: Path | None = None, ca_file: str | None = None,
                 cert_file: str | None = None, key_file: str | None = None, username: str | None = None,
                 password_file: str | None = None, keepalive_s: int = 15) -> MqttSettings:
        """From `mqtt://host:port` / `mqtts://host:port`; files relative to `base_dir`, each checked now.

        Raises ConfigError naming a bad URL or a missing file.
        """
        u = urlsplit(url)
        if u.scheme not in DEFAULT_PORTS or not u.hostname:
            raise ConfigError(f"invalid MQTT URL {url!r}: use mqtt://HOST:PORT or mqtts://HOST:PORT")
        try:
            port = u.port or DEFAULT_PORTS[u.scheme]
        except ValueError:
            raise ConfigError(f"invalid MQTT URL {url!r}: bad port") from None

        def path(p: str | None, what: str) -> str | None:
            if p is None:
                return None
            full = Path(p).expanduser()
            if not full.is_absolute() and base_dir is not None:
                full = base_dir / full
            if not full.is_file():
                raise ConfigError(f"[amr] {what} not found: {full}")
            return str(full)

        password = None
        if password_file is not None:
            lines = Path(str(path(password_file, "password_file"))).read_text(encoding="utf-8").splitlines()
            password = lines[0] if lines else ""
        return cls(u.hostname, port, u.scheme == "mqtts", path(ca_file, "ca_file"), path(cert_file, "cert_file"),
                   path(key_file, "key_file"), username, password, keepalive_s)


class MqttLink:
    """One MQTT client: `start()` connects in the background and keeps reconnecting; after each
    connect it subscribes `subscriptions` and calls `on_connect` (e.g. to publish retained state)."""

    def __init__(self, settings: MqttSettings, client_id: str, *, subscriptions: Sequence[tuple[str, int]] = (),
                 on_message: Callable[[str, bytes], None] | None = None, on_connect: Callable[[], None] | None = None,
                 will: Will | None = None) -> None:
        import paho.mqtt.client as paho

        self.settings, self.client_id = settings, client_id
        self._subscriptions = list(subscriptions)
        self._on_message, self._on_connect = on_message, on_connect
        self.connected = threading.Event()  # connected, and the subscriptions acknowledged
        self.connects = 0  # successful connects so far (1 + reconnects)
        self._refusals_logged: set[str] = set()
        c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=True,
                        protocol=paho.MQTTv311)
        c.reconnect_delay_set(settings.reconnect_min_s, settings.reconnect_max_s)  # type: ignore[arg-type]
        if settings.tls:
            c.tls_set(ca_certs=settings.ca_file, certfile=settings.cert_file, keyfile=settings.key_file,
                      cert_reqs=ssl.CERT_REQUIRED, tls_version=ssl.PROTOCOL_TLS_CLIENT)
        if settings.username is not None:
            c.username_pw_set(settings.username, settings.password)
        if will is not None:
            c.will_set(will.topic, will.payload, qos=will.qos, retain=will.retain)
        c.on_connect = self._connected
        c.on_disconnect = self._disconnected
        c.on_subscribe = self._subscribed
        c.on_connect_fail = self._connect_failed
        self._fails = 0
        self._sub_mid: int | None = None
        c.on_message = self._message
        self._client = c
        self._started = False

    # ------------------------------------------------------------------ paho callbacks (network thread)

    def _connected(self, client: object, _userdata: object, _flags: object, reason_code: object,
                   _properties: object) -> None:
        if getattr(reason_code, "is_failure", False):
            why = str(reason_code)
            level = logging.ERROR if why not in self._refusals_logged else logging.DEBUG
            self._refusals_logged.add(why)
            log.log(level, "MQTT broker %s refused %s: %s", self.settings.url, self.client_id, why)
            return
        self.connects += 1
        self._fails = 0
        log.info("MQTT %s connected to %s%s", self.client_id, self.settings.url,
                 "" if self.connects == 1 else f" (reconnect {self.connects - 1})")
        if self._subscriptions:
            # `connected` waits for the SUBACK: a message published before it would not reach us
            _rc, self._sub_mid = self._client.subscribe(list(self._subscriptions))
        else:
            self._ready()

    def _ready(self) -> None:
        self.connected.set()
        if self._on_connect is not None:
            try:
                self._on_connect()
            except Exception:  # never let a callback kill paho's thread
                log.exception("MQTT on_connect handler failed")

    def _connect_failed(self, _client: object, _userdata: object) -> None:
        self._fails += 1
        level = logging.WARNING if self._fails in (1, 10) or self._fails % 100 == 0 else logging.DEBUG
        log.log(level, "MQTT %s cannot reach the broker %s (attempt %d): retrying", self.client_id,
                self.settings.url, self._fails)

    def _subscribed(self, _client: object, _userdata: object, mid: int, reason_codes: object,
                    _properties: object) -> None:
        if mid != self._sub_mid:
            return
        refused = [str(rc) for rc in (reason_codes or []) if getattr(rc, "is_failure", False)]  # type: ignore[attr-defined]
        if refused:
            log.error("MQTT broker %s refused subscriptions of %s: %s", self.settings.url, self.client_id, refused)
        self._ready()

    def _disconnected(self, _client: object, _userdata: object, _flags: object, reason_code: object,
                      _properties: object) -> None:
        was = self.connected.is_set()
        self.connected.clear()
        if was and self._started:
            log.warning("MQTT %s lost the broker %s (%s): reconnecting", self.client_id, self.settings.url, reason_code)

    def _message(self, _client: object, _userdata: object, msg: object) -> None:
        if self._on_message is None:
            return
        try:
            self._on_message(msg.topic, msg.payload)  # type: ignore[attr-defined]
        except Exception:
            log.exception("MQTT message handler failed on %s", getattr(msg, "topic", "?"))

    # ------------------------------------------------------------------ API

    def start(self) -> None:
        """Connect in the background (and keep reconnecting); returns at once."""
        self._client.connect_async(self.settings.host, self.settings.port, keepalive=self.settings.keepalive_s)
        self._client.loop_start()
        self._started = True

    def wait_connected(self, timeout_s: float) -> bool:
        return self.connected.wait(timeout_s)

    def publish(self, topic: str, payload: bytes | str, *, qos: int = 0, retain: bool = False,
                wait_s: float | None = None) -> bool:
        """Publish; with `wait_s`, wait that long for it to leave (QoS 0) or be acknowledged (QoS 1).
        False when not connected (a QoS 0 message is then dropped, as MQTT does)."""
        if not self.connected.is_set():
            return False
        info = self._client.publish(topic, payload, qos=qos, retain=retain)
        if info.rc != 0:
            return False
        if wait_s is not None:
            try:
                info.wait_for_publish(wait_s)
            except (RuntimeError, ValueError):
                return False
            return info.is_published()
        return True

    def stop(self) -> None:
        """Disconnect cleanly (the broker then does NOT send the last will) and stop the thread."""
        if not self._started:
            return
        self._started = False  # before the disconnect: the callback then knows it was ours
        try:
            self._client.disconnect()
        finally:
            self._client.loop_stop()
        self.connected.clear()

    def drop(self) -> None:
        """Close the socket without a DISCONNECT: the broker sends the last will (tests, a crash)."""
        if not self._started:
            return
        self._started = False
        self._client.loop_stop()
        sock = self._client.socket()
        if sock is not None:
            sock.close()
        self.connected.clear()
