// Typed failures: every error hairpt reports carries a kind, and each kind has its own exit code
// (docs/RENDERER.md). main() catches once, prints one JSON error line on stdout and one human line on stderr.
#pragma once
#include <stdexcept>
#include <string>

namespace hl {

enum class ErrorKind {
  Internal,     // 1: anything else (a bug, an unexpected VkResult, an output file that cannot be written)
  Usage,        // 2: bad arguments, unknown command or option
  BadScene,     // 3: not a prepared scene, unsupported version, a missing or mistyped field, a bad array file
  NoDevice,     // 4: no Vulkan instance or device, no device that can trace, --device not found, capability missing
  DeviceLost,   // 5: VK_ERROR_DEVICE_LOST
  OutOfMemory,  // 6: VK_ERROR_OUT_OF_{DEVICE,HOST}_MEMORY, other allocation failures, std::bad_alloc
  Cancelled,    // 7: hairpt serve: the render was cancelled by a `cancel` request (never an exit of hairpt render)
};

inline const char* error_kind_name(ErrorKind k) {
  switch (k) {
    case ErrorKind::Usage: return "usage";
    case ErrorKind::BadScene: return "bad_scene";
    case ErrorKind::NoDevice: return "no_device";
    case ErrorKind::DeviceLost: return "device_lost";
    case ErrorKind::OutOfMemory: return "out_of_memory";
    case ErrorKind::Cancelled: return "canceled";
    case ErrorKind::Internal: break;
  }
  return "internal";
}

inline int error_exit_code(ErrorKind k) {
  switch (k) {
    case ErrorKind::Usage: return 2;
    case ErrorKind::BadScene: return 3;
    case ErrorKind::NoDevice: return 4;
    case ErrorKind::DeviceLost: return 5;
    case ErrorKind::OutOfMemory: return 6;
    case ErrorKind::Cancelled: return 7;
    case ErrorKind::Internal: break;
  }
  return 1;
}

// hl::Error without a kind is internal; the subclasses below name the others.
struct Error : std::runtime_error {
  explicit Error(const std::string& message, ErrorKind k = ErrorKind::Internal) : std::runtime_error(message), kind(k) {}
  ErrorKind kind;
};

struct UsageError : Error {
  explicit UsageError(const std::string& m) : Error(m, ErrorKind::Usage) {}
};
struct SceneError : Error {
  explicit SceneError(const std::string& m) : Error(m, ErrorKind::BadScene) {}
};
struct NoDeviceError : Error {
  explicit NoDeviceError(const std::string& m) : Error(m, ErrorKind::NoDevice) {}
};
struct DeviceLostError : Error {
  explicit DeviceLostError(const std::string& m) : Error(m, ErrorKind::DeviceLost) {}
};
struct CancelledError : Error {
  explicit CancelledError(const std::string& m) : Error(m, ErrorKind::Cancelled) {}
};
struct OutOfMemoryError : Error {
  explicit OutOfMemoryError(const std::string& m) : Error(m, ErrorKind::OutOfMemory) {}
};

}  // namespace hl
