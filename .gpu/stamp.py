"""Run a command, print each output line with the seconds since the command started."""
import subprocess, sys, time
t0 = time.time()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
for line in p.stdout:
    print(f"{time.time() - t0:7.2f} s | {line.rstrip()[:200]}", flush=True)
print(f"{time.time() - t0:7.2f} s | exit {p.wait()}", flush=True)
