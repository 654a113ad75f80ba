"""Write a gzip-compressed newc cpio archive (a Linux initramfs) from a directory tree.

Usage: python3 mkinitramfs.py SRC_DIR OUT.cpio.gz

No cpio binary is needed: the newc format is a 110-byte ASCII header per entry
("070701", then 13 eight-digit hex fields), the NUL-terminated name padded to 4 bytes,
the data padded to 4 bytes, and a final "TRAILER!!!" entry. Every entry is owned by root.
"""

from __future__ import annotations

import gzip
import os
import stat
import sys
from pathlib import Path


def _pad4(n: int) -> bytes:
    return b"\0" * ((4 - n % 4) % 4)


def _entry(name: str, mode: int, data: bytes, ino: int, nlink: int = 1) -> bytes:
    raw = name.encode() + b"\0"
    fields = (ino, mode, 0, 0, nlink, 0, len(data), 0, 0, 0, 0, len(raw), 0)
    head = b"070701" + b"".join(f"{f:08x}".encode() for f in fields)
    return head + raw + _pad4(len(head) + len(raw)) + data + _pad4(len(data))


def build(src: Path) -> bytes:
    out = []
    ino = 1
    for root, dirs, files in os.walk(src):
        dirs.sort()
        for name in sorted(dirs) + sorted(files):
            path = Path(root) / name
            rel = str(path.relative_to(src))
            st = path.lstat()
            if stat.S_ISLNK(st.st_mode):
                data = os.readlink(path).encode()
            elif stat.S_ISREG(st.st_mode):
                data = path.read_bytes()
            else:
                data = b""
            out.append(_entry(rel, st.st_mode, data, ino, 2 if stat.S_ISDIR(st.st_mode) else 1))
            ino += 1
    out.append(_entry("TRAILER!!!", 0, b"", 0))
    return b"".join(out)


def main() -> int:
    if len(sys.argv) != 3:
        print("usage: mkinitramfs.py SRC_DIR OUT.cpio.gz", file=sys.stderr)
        return 2
    blob = build(Path(sys.argv[1]))
    Path(sys.argv[2]).write_bytes(gzip.compress(blob, compresslevel=6, mtime=0))
    return 0


if __name__ == "__main__":
    sys.exit(main())
