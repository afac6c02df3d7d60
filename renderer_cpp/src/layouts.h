// `hairpt layouts --json` (layouts.cpp).
#pragma once
#include <nlohmann/json.hpp>

namespace hl {

nlohmann::json layouts_json();

}  // namespace hl
