"""``python -m rig.dobot``: run an emulated Dobot Magician on a pty until Ctrl-C."""

from tahsc.rig.dobot.emulator import main

main()
