#!/usr/bin/env python3
"""Scrapes a bridge's /metrics alone and beside slow clients, side by side in one run.

    tools/bridge/scrape-beside-slow-clients.py PORT [ROUNDS]

PORT is the bridge's [metrics] listen port on 127.0.0.1. Each round: 20 scrapes alone, then
20 beside 8 clients that each send one byte of a request line every 1.5 s; the medians and
their ratio are printed. Last, a request line of up to 64 MiB is sent without an end, and
the bytes the sockets took before the bridge closed the connection are printed.
"""
import socket
import statistics
import sys
import threading
import time

ADDR = ("127.0.0.1", int(sys.argv[1]))
ROUNDS = int(sys.argv[2]) if len(sys.argv) > 2 else 3


def scrape():
    start = time.perf_counter()
    s = socket.create_connection(ADDR)
    s.settimeout(30)
    s.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
    data = b""
    while chunk := s.recv(65536):
        data += chunk
    s.close()
    if b" 200 " not in data.split(b"\r\n", 1)[0]:
        raise SystemExit(f"a scrape was not answered: {data[:120]!r}")
    return (time.perf_counter() - start) * 1e3


def slow(stop):
    s = socket.create_connection(ADDR)
    for byte in b"GET /metrics HTTP/1.1\r\n":
        if stop.is_set():
            break
        try:
            s.sendall(bytes([byte]))
        except OSError:
            break
        time.sleep(1.5)


for n in range(ROUNDS):
    alone = statistics.median(scrape() for _ in range(20))
    stop = threading.Event()
    clients = [threading.Thread(target=slow, args=(stop,), daemon=True) for _ in range(8)]
    for c in clients:
        c.start()
    time.sleep(0.5)
    beside = statistics.median(scrape() for _ in range(20))
    stop.set()
    print(f"round {n + 1}: median {alone:.2f} ms alone, {beside:.2f} ms beside 8 slow clients ({beside / alone:.2f}x)")
    time.sleep(2.5)  # the slow clients' connections end

s = socket.create_connection(ADDR)
s.settimeout(10)
sent = 0
try:
    s.sendall(b"GET /")
    while sent < 64 << 20:
        sent += s.send(b"a" * 65536)
except OSError:
    pass
print(f"64 MiB request line: the sockets took {sent} bytes before the bridge closed it")
