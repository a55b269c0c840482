"""A server's end of this host's iceoryx2 (shared memory): one request-response service per
server, ``apex/env/<name>/<server-id>``, with one client at most (the actor that claimed it),
and two event services beside it that wake the side waiting for the other
(``…/to-server``, ``…/to-actor``), so neither spins. The Rust side is
``transport/src/env_port.rs``; the limits below must match its."""

import ctypes
import os
import secrets

import iceoryx2 as iox2

PREFIX = "apex/env"
_BYTES = iox2.Slice[ctypes.c_uint8]
MAX_ACTIVE_REQUESTS = 2
MAX_RESPONSE_BUFFER = 2


def base_name(name, server_id):
    return f"{PREFIX}/{name}/{server_id}"


class ServerPort:
    """Creates the services of one new server of ``name`` and answers its client."""

    def __init__(self, name):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.id = f"{os.getpid()}-{secrets.token_hex(4)}"
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"apex-env-{self.id}"))
            # Ctrl-C and SIGTERM stay Python's: serve() then closes the ports on its way out.
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        base = base_name(name, self.id)
        service = (
            self.node.service_builder(iox2.ServiceName.new(base))
            .request_response(_BYTES, _BYTES)
            .max_clients(1)
            .max_servers(1)
            .max_active_requests_per_client(MAX_ACTIVE_REQUESTS)
            .max_response_buffer_size(MAX_RESPONSE_BUFFER)
            .create()
        )
        self.server = (
            service.server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        event = lambda suffix: self.node.service_builder(iox2.ServiceName.new(base + suffix)).event().create()
        self.listener = event("/to-server").listener_builder().create()
        self.notifier = event("/to-actor").notifier_builder().create()

    def take(self):
        """The next question and its bytes, or ``None`` when none has come."""
        request = self.server.receive()
        if request is None:
            return None
        return request, ctypes.string_at(request.payload_ptr, request.header.number_of_elements)

    def wait(self, timeout_s):
        """Waits until the actor says a question came, or ``timeout_s``, or a signal (SIGTERM,
        Ctrl-C: the caller then sees its stop)."""
        try:
            self.listener.timed_wait(iox2.Duration.from_secs_f64(timeout_s))
        except iox2.ListenerWaitError:
            pass

    def answer(self, request, data):
        response = request.loan_slice_uninit(len(data))
        ctypes.memmove(response.payload_ptr, data, len(data))
        response.assume_init().send()
        request.delete()
        self.notifier.notify()

    def close(self):
        for port in (self.server, self.listener, self.notifier):
            port.delete()
        # The node goes with its last reference (its services with it).
        self.node = None
