"""A bleak backend whose radio is a bumble central on an in-process virtual link.

Why: it lets the real ``bleak.BleakClient``/``BleakScanner`` code talk to the
simulated robot base through a real ATT/GATT stack (bumble's host and
controller) without kernel Bluetooth. Two bumble devices are joined by
``bumble.controller.Controller`` + ``bumble.link.LocalLink``; everything runs
in the caller's asyncio loop.

Usage::

    air = VirtualAir()
    sim = RobotBaseSimulator(air, ...)          # peripheral on the same air
    base = RobotBase(config, backend=air.bleak_backend())

Known traps handled here: connecting to an address that is not advertising
can hang in the virtual controller, so :meth:`BumbleBleakClient.connect` scans
for the target first and bounds everything with ``asyncio.timeout``.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any, ClassVar

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, AdvertisementDataCallback, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDeviceNotFoundError, BleakError
from bleak.uuids import normalize_uuid_str
from bumble import core, gatt
from bumble.controller import Controller
from bumble.core import AdvertisingData
from bumble.device import Advertisement, Connection, Device, Peer
from bumble.hci import Address
from bumble.host import Host
from bumble.link import LocalLink
from bumble.transport.common import AsyncPipeSink

from drivers.robot_base.driver import BleakBackendClasses

log = logging.getLogger(__name__)

PREFERRED_MTU = 247  # what an ESP32 (NimBLE) peripheral typically accepts
_SERVICE_UUID_LIST_TYPES = (
    AdvertisingData.INCOMPLETE_LIST_OF_16_BIT_SERVICE_CLASS_UUIDS,
    AdvertisingData.COMPLETE_LIST_OF_16_BIT_SERVICE_CLASS_UUIDS,
    AdvertisingData.INCOMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS,
    AdvertisingData.COMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS,
)
_PROPERTY_NAMES = {
    gatt.Characteristic.Properties.BROADCAST: "broadcast",
    gatt.Characteristic.Properties.READ: "read",
    gatt.Characteristic.Properties.WRITE_WITHOUT_RESPONSE: "write-without-response",
    gatt.Characteristic.Properties.WRITE: "write",
    gatt.Characteristic.Properties.NOTIFY: "notify",
    gatt.Characteristic.Properties.INDICATE: "indicate",
    gatt.Characteristic.Properties.AUTHENTICATED_SIGNED_WRITES: "authenticated-signed-writes",
    gatt.Characteristic.Properties.EXTENDED_PROPERTIES: "extended-properties",
}


def bleak_uuid(uuid: core.UUID) -> str:
    """bumble UUID -> bleak's normalised lowercase 128-bit string."""
    return normalize_uuid_str(uuid.to_hex_str("-"))


class VirtualAir:
    """One simulated radio band: a LocalLink plus the host's central device.

    Scanning is reference-counted because the host's one controller serves
    both ``BleakScanner`` and the pre-connect scan of ``BleakClient``.
    """

    def __init__(self) -> None:
        self.link = LocalLink()
        self._device_count = 0
        self._central: Device | None = None
        self._central_lock = asyncio.Lock()
        self._scan_listeners: list[Callable[[Advertisement], None]] = []
        self.last_seen: dict[str, Address] = {}  # str(address) -> typed address

    def new_device(self, name: str) -> Device:
        """A bumble device with its own virtual controller on this link."""
        self._device_count += 1
        address = Address(":".join([f"{0xC0 + self._device_count:02X}"] * 6))
        controller = Controller(f"{name}-controller", link=self.link, public_address=str(address))
        return Device(name=name, address=address, host=Host(controller, AsyncPipeSink(controller)))

    async def central(self) -> Device:
        """The host computer's device (created and powered on once)."""
        async with self._central_lock:
            if self._central is None:
                device = self.new_device("host")
                await device.power_on()
                device.on(Device.EVENT_ADVERTISEMENT, self._dispatch_advertisement)
                self._central = device
            return self._central

    def _dispatch_advertisement(self, advertisement: Advertisement) -> None:
        self.last_seen[str(advertisement.address)] = advertisement.address
        for listener in list(self._scan_listeners):
            listener(advertisement)

    async def add_scan_listener(self, listener: Callable[[Advertisement], None], active: bool = True) -> None:
        """Deliver advertisements to ``listener``; starts scanning for the first one."""
        central = await self.central()
        self._scan_listeners.append(listener)
        if len(self._scan_listeners) == 1:
            await central.start_scanning(active=active, filter_duplicates=False)

    async def remove_scan_listener(self, listener: Callable[[Advertisement], None]) -> None:
        """Stop delivering to ``listener``; stops scanning after the last one."""
        if listener not in self._scan_listeners:
            return
        self._scan_listeners.remove(listener)
        if not self._scan_listeners and self._central is not None and self._central.scanning:
            await self._central.stop_scanning()

    async def wait_for_advertiser(self, address: str) -> Address:
        """Scan until ``address`` advertises; connecting blind can hang the virtual controller."""
        seen: asyncio.Future[Address] = asyncio.get_running_loop().create_future()

        def listener(advertisement: Advertisement) -> None:
            if str(advertisement.address).upper() == address.upper() and advertisement.is_connectable and not seen.done():
                seen.set_result(advertisement.address)

        await self.add_scan_listener(listener)
        try:
            return await seen
        finally:
            await self.remove_scan_listener(listener)

    def bleak_backend(self, pairing_key: bytes | None | str = "sim") -> BleakBackendClasses:
        """bleak client and scanner classes bound to this air (pass as ``backend=``).

        ``pairing_key``: the key the driver pairs with when its config names
        none; by default the simulator's ``SIM_PAIRING_KEY``; None: the driver
        attempts no pairing (an unpaired central).
        """
        if pairing_key == "sim":
            from drivers.robot_base.simulator import SIM_PAIRING_KEY  # here: the simulator imports this module

            pairing_key = SIM_PAIRING_KEY
        scanner = type("BumbleBleakScanner", (BumbleBleakScanner,), {"air": self})
        client = type("BumbleBleakClient", (BumbleBleakClient,), {"air": self})
        return BleakBackendClasses(client=client, scanner=scanner, pairing_key=pairing_key if isinstance(pairing_key, bytes) else None)


def advertisement_data(advertisement: Advertisement) -> AdvertisementData:
    """Translate bumble's parsed advertisement into bleak's ``AdvertisementData``."""
    data = advertisement.data
    local_name = data.get(AdvertisingData.COMPLETE_LOCAL_NAME) or data.get(AdvertisingData.SHORTENED_LOCAL_NAME)
    service_uuids = [
        bleak_uuid(uuid) for ad_type in _SERVICE_UUID_LIST_TYPES for uuids in data.get_all(ad_type) for uuid in uuids
    ]
    manufacturer_data = {company: bytes(payload) for company, payload in data.get_all(AdvertisingData.MANUFACTURER_SPECIFIC_DATA)}
    tx_power = data.get(AdvertisingData.TX_POWER_LEVEL)
    return AdvertisementData(
        local_name=local_name if isinstance(local_name, str) else None,
        manufacturer_data=manufacturer_data,
        service_data={},
        service_uuids=service_uuids,
        tx_power=tx_power if isinstance(tx_power, int) else None,
        rssi=advertisement.rssi,
        platform_data=(advertisement,),
    )


class BumbleBleakScanner(BaseBleakScanner):
    """``BaseBleakScanner`` over :class:`VirtualAir`; obtain via ``air.bleak_backend()``."""

    air: ClassVar[VirtualAir]

    def __init__(
        self,
        detection_callback: AdvertisementDataCallback | None,
        service_uuids: list[str] | None,
        scanning_mode: str = "active",
        **kwargs: Any,
    ) -> None:
        super().__init__(detection_callback, service_uuids)
        self._active = scanning_mode == "active"

    async def start(self) -> None:
        self.seen_devices = {}
        await self.air.add_scan_listener(self._on_advertisement, active=self._active)

    async def stop(self) -> None:
        await self.air.remove_scan_listener(self._on_advertisement)

    def _on_advertisement(self, advertisement: Advertisement) -> None:
        adv = advertisement_data(advertisement)
        if not self.is_allowed_uuid(adv.service_uuids):
            return
        address = str(advertisement.address)
        device = self.create_or_update_device(address, address, adv.local_name, advertisement.address, adv)
        self.call_detection_callbacks(device, adv)


class BumbleBleakClient(BaseBleakClient):
    """``BaseBleakClient`` over a bumble central on :class:`VirtualAir`."""

    air: ClassVar[VirtualAir]

    def __init__(
        self,
        address_or_ble_device: BLEDevice | str,
        *,
        disconnected_callback: Callable[[], None] | None,
        timeout: float,
        **kwargs: Any,
    ) -> None:
        super().__init__(address_or_ble_device, disconnected_callback=disconnected_callback, timeout=timeout)
        self._connection: Connection | None = None
        self._peer: Peer | None = None
        self._disconnect_requested = False
        self._subscribers: dict[int, Callable[[bytes], None]] = {}

    @property
    def name(self) -> str:
        return self.address

    @property
    def mtu_size(self) -> int:
        return self._connection.att_mtu if self._connection is not None else 23

    @property
    def is_connected(self) -> bool:
        return self._connection is not None

    async def connect(self, pair: bool, **kwargs: Any) -> None:
        if pair:
            log.info("pairing is not simulated; connecting without it")
        try:
            async with asyncio.timeout(self._timeout):
                central = await self.air.central()
                target = await self.air.wait_for_advertiser(self.address)
                connection = await central.connect(target, timeout=self._timeout)
                self._attach(connection)
                peer = Peer(connection)
                await peer.request_mtu(PREFERRED_MTU)
                self.services = await self._discover(peer)
                self._peer = peer
        except TimeoutError:
            await self._abandon()
            raise BleakDeviceNotFoundError(self.address, f"no connectable device {self.address} within {self._timeout} s") from None
        except core.BaseBumbleError as exc:
            await self._abandon()
            raise BleakError(f"connect to {self.address} failed: {exc}") from exc

    def _attach(self, connection: Connection) -> None:
        self._connection = connection
        self._disconnect_requested = False
        connection.on(connection.EVENT_DISCONNECTION, self._on_disconnection)

    async def _abandon(self) -> None:
        """Drop a half-made connection so a failed connect leaves nothing behind."""
        connection, self._connection, self._peer = self._connection, None, None
        if connection is not None:
            self._disconnect_requested = True
            try:
                async with asyncio.timeout(1.0):
                    await connection.disconnect()
            except (TimeoutError, core.BaseBumbleError):
                pass

    def _on_disconnection(self, reason: int) -> None:
        self._connection = None
        self._peer = None
        self._subscribers.clear()
        if not self._disconnect_requested and self._disconnected_callback is not None:
            asyncio.get_running_loop().call_soon(self._disconnected_callback)

    async def _discover(self, peer: Peer) -> BleakGATTServiceCollection:
        """Full discovery, mapped into bleak's service/characteristic/descriptor objects."""
        collection = BleakGATTServiceCollection()
        await peer.discover_services()
        for service_proxy in peer.services:
            service = BleakGATTService(service_proxy, service_proxy.handle, bleak_uuid(service_proxy.uuid))
            collection.add_service(service)
            await service_proxy.discover_characteristics()
            for char_proxy in service_proxy.characteristics:
                properties = [name for flag, name in _PROPERTY_NAMES.items() if char_proxy.properties & flag]
                characteristic = BleakGATTCharacteristic(
                    char_proxy,
                    char_proxy.handle,
                    bleak_uuid(char_proxy.uuid),
                    properties,  # type: ignore[arg-type]
                    lambda: self.mtu_size - 3,
                    service,
                )
                collection.add_characteristic(characteristic)
                await char_proxy.discover_descriptors()
                for desc_proxy in char_proxy.descriptors:
                    collection.add_descriptor(
                        BleakGATTDescriptor(desc_proxy, desc_proxy.handle, bleak_uuid(desc_proxy.type), characteristic)
                    )
        return collection

    async def disconnect(self) -> None:
        connection = self._connection
        if connection is None:
            return
        self._disconnect_requested = True
        try:
            async with asyncio.timeout(self._timeout):
                await connection.disconnect()
        except core.BaseBumbleError as exc:
            raise BleakError(f"disconnect from {self.address} failed: {exc}") from exc
        self._connection = None
        self._peer = None

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        raise NotImplementedError("pairing is not simulated by the bumble backend")

    async def unpair(self) -> None:
        raise NotImplementedError("pairing is not simulated by the bumble backend")

    def _require_peer(self) -> Peer:
        if self._peer is None:
            raise BleakError("Not connected")
        return self._peer

    async def _gatt(self, operation: str, coroutine: Any) -> Any:
        """Await a bumble GATT operation, mapping its failures to ``BleakError``."""
        try:
            async with asyncio.timeout(self._timeout):
                return await coroutine
        except TimeoutError:
            raise BleakError(f"{operation} on {self.address} timed out after {self._timeout} s") from None
        except core.BaseBumbleError as exc:
            raise BleakError(f"{operation} on {self.address} failed: {exc}") from exc

    async def read_gatt_char(self, characteristic: BleakGATTCharacteristic, *, use_cached: bool = False, **kwargs: Any) -> bytearray:
        peer = self._require_peer()
        return bytearray(await self._gatt("read", peer.read_value(characteristic.handle)))

    async def read_gatt_descriptor(self, descriptor: BleakGATTDescriptor, *, use_cached: bool = False, **kwargs: Any) -> bytearray:
        peer = self._require_peer()
        return bytearray(await self._gatt("read descriptor", peer.read_value(descriptor.handle)))

    async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any, response: bool) -> None:
        peer = self._require_peer()
        await self._gatt("write", peer.write_value(characteristic.handle, bytes(data), with_response=response))

    async def write_gatt_descriptor(self, descriptor: BleakGATTDescriptor, data: Any) -> None:
        peer = self._require_peer()
        await self._gatt("write descriptor", peer.write_value(descriptor.handle, bytes(data), with_response=True))

    async def start_notify(self, characteristic: BleakGATTCharacteristic, callback: NotifyCallback, **kwargs: Any) -> None:
        self._require_peer()

        def subscriber(value: bytes) -> None:
            callback(bytearray(value))

        self._subscribers[characteristic.handle] = subscriber
        await self._gatt("subscribe", characteristic.obj.subscribe(subscriber))

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        self._require_peer()
        subscriber = self._subscribers.pop(characteristic.handle, None)
        await self._gatt("unsubscribe", characteristic.obj.unsubscribe(subscriber))
