"""The shared CAN layer: everything the ECUs, the plants, the runner and the flash tester build on.

It imports nothing of ``firmware``, ``plant_emulator`` or ``hil`` (``tests/platform/
test_import_rule.py`` keeps it so); they import it.

* ``timebase``  the bench's base tick (``TICK_US``), the one definition of the 1 ms period;
* ``dbc``       DBC loading into a :class:`~canlayer.dbc.BusSpec`: messages, nodes, cycle times,
  E2E fields typed by the ``E2E_Role`` signal attribute, lockstep tick-end frames (offline);
* ``codec``     :class:`~canlayer.codec.FrameLayout`, the raw-integer pack/unpack of one frame;
* ``e2e``       E2E protect/check of a frame (CRC, alive counter, data id);
* ``com``       generic RX supervision (acceptance filter, FIFO, E2E, timeouts) and TX scheduling
  (cycle times, counters, protection, signal binding with saturation);
* ``framelog``  candump ``-L`` recording with the modelled lockstep bus timeline;
* ``busload``   frame lengths in bits, planned and measured bus load;
* ``tester``    plays the rest of a bus from the DBC in tests (like ``cantools.tester``);
* ``image``     flash images of a calibration: the layout declared once with ``construct``, build,
  parse and check (CRC-32, HMAC-SHA256 tag), the key file (offline and boot code);
* ``transport`` choosing and opening python-can buses, and the ``unixcan`` interface.

``codec``, ``e2e`` and ``com`` run inside the ECU's 1 ms tick: integers only (they carry the
``# fxp: tick`` marker, so the width-checked mode and the purity scan cover them).
"""

import os as _os

if _os.environ.get("HIL_FXP_CHECK") == "1":
    # Width-checked mode (the test suite): load every tick module through the rewriting hook.
    # It must be installed before any canlayer/firmware submodule is imported.
    from canlayer.checked import install as _install

    _install()
