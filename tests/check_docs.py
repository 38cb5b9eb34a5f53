"""Checks that the docs' code still works: every ```c block of the
installed docs is compiled against the public headers and the client
library (a block with a main() is also linked and run against a real
daemon), and every ```python block is run against that daemon with the
Python package as installed. A block's socket path "/run/raytree/raytree.sock"
becomes the test daemon's. Prints "N passed, N failed" for
tests/run_tests.sh.

usage: check_docs.py BUILD_DIR DOC.md ...
"""
import os
import re
import subprocess
import sys
import tempfile

DEFAULT_SOCKET = "/run/raytree/raytree.sock"
FENCE = re.compile(r"^( *)```(c|python)\s*$")


def blocks(path):
    """(language, first line, code) of each fenced c or python block."""
    lines = open(path, encoding="utf-8").read().split("\n")
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang, start = len(m.group(1)), m.group(2), i + 1
        body = []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i][indent:])
            i += 1
        yield lang, start, "\n".join(body) + "\n"
        i += 1


def start_daemon(build, tmp):
    sock = os.path.join(tmp, "rt.sock")
    log = open(os.path.join(tmp, "daemon.log"), "w+")
    p = subprocess.Popen([os.path.join(build, "raytreed"), "--socket", sock,
                          "--warm-rays", "0", "--log-level", "warn"],
                         stderr=log)
    for _ in range(1200):
        log.seek(0)
        if "raytreed: ready" in log.read():
            return p, sock
        if p.poll() is not None:
            break
        subprocess.run(["sleep", "0.1"])
    p.kill()
    sys.exit("check_docs: raytreed did not get ready")


def check_c(build, tmp, sock, code, name):
    src = os.path.join(tmp, "snippet.c")
    open(src, "w").write(code.replace(DEFAULT_SOCKET, sock))
    flags = ["-std=c11", "-D_GNU_SOURCE", "-Wall", "-Wextra", "-Werror",
             "-Iinclude"]
    if "int main" not in code:
        r = subprocess.run(["cc"] + flags + ["-c", src, "-o",
                                             os.path.join(tmp, "s.o")],
                           capture_output=True, text=True)
        return r.returncode == 0, r.stderr
    exe = os.path.join(tmp, "snippet")
    r = subprocess.run(["cc"] + flags + [src, "-o", exe,
                                         os.path.join(build,
                                                      "libraytree_client.a"),
                                         "-lprotobuf-c", "-lm"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return False, r.stderr
    r = subprocess.run([exe], capture_output=True, text=True, timeout=120)
    return r.returncode == 0, r.stdout + r.stderr


def check_python(python, tmp, sock, code):
    src = os.path.join(tmp, "snippet.py")
    open(src, "w").write(code.replace(DEFAULT_SOCKET, sock))
    r = subprocess.run([python, "-P", src], capture_output=True, text=True,
                       timeout=120, cwd=tmp)
    return r.returncode == 0, r.stdout + r.stderr


def main():
    build, docs = os.path.abspath(sys.argv[1]), sys.argv[2:]
    python = os.path.join(build, "venv", "bin", "python")
    passed = failed = 0
    with tempfile.TemporaryDirectory(prefix="raytree-docs-") as tmp:
        daemon, sock = start_daemon(build, tmp)
        try:
            for doc in docs:
                for lang, line, code in blocks(doc):
                    name = "%s:%d (%s)" % (doc, line, lang)
                    if lang == "c":
                        ok, out = check_c(build, tmp, sock, code, name)
                    else:
                        ok, out = check_python(python, tmp, sock, code)
                    if ok:
                        passed += 1
                        print("ok   " + name)
                    else:
                        failed += 1
                        print("FAIL " + name)
                        print(out[-3000:])
        finally:
            daemon.terminate()
            daemon.wait(timeout=60)
    print("%d passed, %d failed" % (passed, failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
