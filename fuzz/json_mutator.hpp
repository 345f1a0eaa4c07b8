#pragma once
// A structure-aware mutator for JSON inputs (libFuzzer's LLVMFuzzerCustomMutator). Byte-level
// mutations mostly break the syntax or the vocabulary; this one, half of the time, parses the
// input and changes one node: a number to an edge value (int, int64 and uint64 limits, 1e308,
// -0, the denormal), a value to a vocabulary string or another type, a key added from the
// parser's vocabulary, removed or renamed, an array resized or an element appended or removed,
// a subtree copied, a command wrapped in a list. The other half, and
// for inputs that are not JSON, it leaves the work to libFuzzer's own mutations.
//
// Include once per fuzz target and put SELFTUNE_FUZZ_JSON_MUTATOR at namespace scope.

#include <nlohmann/json.hpp>

#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <random>
#include <vector>

extern "C" std::size_t LLVMFuzzerMutate(std::uint8_t* data, std::size_t size, std::size_t max_size);

namespace selftune::fuzz {

/// Every key and enum string the parser knows (keep in step with fuzz/json.dict).
inline constexpr std::array kVocabulary{
    "sample_time", "setpoint", "mode", "identification", "voltage_limit", "estimator", "prbs", "pd",
    "pole_placement", "supervisor", "safety", "order", "lambda", "delta", "forgetting", "trace_bound_factor",
    "theta0", "freeze_on_low_excitation", "excitation_threshold", "excitation_window", "freeze_after",
    "resume_factor", "enabled", "bits", "amplitude", "seed", "divider", "kp", "kd", "alpha", "zeta", "wn", "form",
    "min_rcond", "gain_sign", "converge_window", "converge_tolerance", "position_min", "position_max", "max_rate",
    "stuck_after", "reset_estimator", "clear_fault", "plant", "motor", "La", "Ra", "Jm", "Bm", "Kb", "Km", "noise_std",
    "quantization", "load_torque", "initial_angle", "name", "description", "duration", "events", "t", "off", "pd",
    "adaptive", "auto", "exponential", "directional", "paper", "2dof", "friction", "coulomb", "static",
    "stribeck_speed", "dead_zone", "backlash", "sensor_bias", "sensor_dead_band", "substep", "preset", "lab-servo",
    "ideal", "freeze_on_no_response", "response_window", "max_amplitude", "method", "erls", "iv", "iv_prefilter",
    "converge_max_std", "friction_model", "offset_model", "motion_speed", "friction_compensation", "hold_band",
    "robust_sigmas"};

inline nlohmann::json edge_number(std::minstd_rand& rng) {
  using nlohmann::json;
  switch (rng() % 22) {
    case 0: return json(0);
    case 1: return json(-1);
    case 2: return json(1);
    case 3: return json(2);
    case 4: return json(3);
    case 5: return json(4);
    case 6: return json(std::numeric_limits<int>::max());
    case 7: return json(std::int64_t{std::numeric_limits<int>::max()} + 1);
    case 8: return json(std::int64_t{std::numeric_limits<int>::min()} - 1);
    case 9: return json(std::numeric_limits<std::int64_t>::max());
    case 10: return json(std::numeric_limits<std::int64_t>::min());
    case 11: return json(std::numeric_limits<std::uint64_t>::max());
    case 12: return json(std::numeric_limits<std::uint64_t>::max() - 1);
    case 13: return json(1e308);
    case 14: return json(-1e308);
    case 15: return json(-0.0);
    case 16: return json(5e-324);
    case 17: return json(1e-300);
    case 18: return json(0.5);
    case 19: return json(1e6);
    case 20: return json(1e12);
    default: return json(static_cast<double>(rng()) / 1e3 - 1e6);
  }
}

inline nlohmann::json random_value(std::minstd_rand& rng) {
  using nlohmann::json;
  switch (rng() % 8) {
    case 0: return json(kVocabulary[rng() % kVocabulary.size()]);
    case 1: return json(rng() % 2 == 0);
    case 2: return json(nullptr);
    case 3: return json::object();
    case 4: return json::array();
    default: return edge_number(rng);
  }
}

/// One structural change to `j`; false if it found nothing to change.
inline bool mutate_tree(nlohmann::json& j, std::minstd_rand& rng) {
  using nlohmann::json;
  std::vector<json*> nodes;  // iterative walk: the input may be deeply nested
  std::vector<json*> leaves;
  std::vector<json*> stack{&j};
  while (!stack.empty() && nodes.size() < 4096) {
    json* node = stack.back();
    stack.pop_back();
    nodes.push_back(node);
    if (node->is_structured()) {
      for (auto& child : *node) stack.push_back(&child);
    }
    if (!node->is_structured() || node->empty()) leaves.push_back(node);
  }
  // Half the time a leaf gets a new value: most bugs sit in one value at an edge, and every
  // other key of the input must stay valid for it to get past the first error.
  if (!leaves.empty() && rng() % 2 == 0) {
    json& leaf = *leaves[rng() % leaves.size()];
    leaf = rng() % 4 != 0 ? edge_number(rng) : random_value(rng);
    return true;
  }
  json& node = *nodes[rng() % nodes.size()];
  switch (rng() % 10) {
    case 0:
    case 1:
      node = edge_number(rng);
      return true;
    case 2:
      node = random_value(rng);
      return true;
    case 3:
      if (node.is_number()) {
        const double v = node.get<double>();
        const double changed[] = {v + 1, v - 1, v * 2, v / 2, -v, v * 10, v / 10};
        const double next = changed[rng() % 7];
        if (std::abs(next) < 1e15 && next == std::floor(next) && rng() % 2 == 0) {
          node = static_cast<std::int64_t>(next);  // as an integer too
        } else {
          node = next;
        }
        return true;
      }
      [[fallthrough]];
    case 4:
    case 5:
      if (node.is_object()) {
        const char* key = kVocabulary[rng() % kVocabulary.size()];
        node[key] = rng() % 3 == 0 ? json::object() : random_value(rng);
        return true;
      }
      if (node.is_array()) {
        if (rng() % 2 == 0) {  // to a length from 0 to 10, repeating elements: sizes are checked
          const std::size_t length = rng() % 11;
          json resized = json::array();
          for (std::size_t i = 0; i < length; ++i) resized.push_back(node.empty() ? edge_number(rng) : node[i % node.size()]);
          node = std::move(resized);
        } else {
          node.push_back(node.empty() || rng() % 2 == 0 ? edge_number(rng) : json(node[rng() % node.size()]));
        }
        return true;
      }
      return false;
    case 6:
      if (node.is_object() && !node.empty()) {
        auto it = node.begin();
        std::advance(it, static_cast<long>(rng() % node.size()));
        node.erase(it);
        return true;
      }
      if (node.is_array() && !node.empty()) {
        node.erase(rng() % node.size());
        return true;
      }
      return false;
    case 7:
      if (node.is_object() || node.is_array()) {  // a copy of another node in here
        const json other = *nodes[rng() % nodes.size()];
        if (node.is_object()) {
          node[kVocabulary[rng() % kVocabulary.size()]] = other;
        } else {
          node.push_back(other);
        }
        return true;
      }
      return false;
    case 8:
      node = json::array({node});  // a command becomes a list of commands
      return true;
    default:
      if (node.is_object() && !node.empty()) {  // rename a key to another vocabulary word
        auto it = node.begin();
        std::advance(it, static_cast<long>(rng() % node.size()));
        json value = *it;
        node.erase(it);
        node[kVocabulary[rng() % kVocabulary.size()]] = std::move(value);
        return true;
      }
      return false;
  }
}

inline std::size_t mutate_json(std::uint8_t* data, std::size_t size, std::size_t max_size, unsigned int seed) {
  std::minstd_rand rng(seed);
  if (rng() % 2 == 0) return LLVMFuzzerMutate(data, size, max_size);
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(data, data + size);
  } catch (const nlohmann::json::exception&) {
    return LLVMFuzzerMutate(data, size, max_size);
  }
  bool changed = false;
  for (int attempt = 0; attempt < 4 && !changed; ++attempt) changed = mutate_tree(j, rng);
  if (!changed) return LLVMFuzzerMutate(data, size, max_size);
  const std::string text = j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  if (text.size() > max_size) return LLVMFuzzerMutate(data, size, max_size);
  std::memcpy(data, text.data(), text.size());
  return text.size();
}

}  // namespace selftune::fuzz

#define SELFTUNE_FUZZ_JSON_MUTATOR                                                                        \
  extern "C" std::size_t LLVMFuzzerCustomMutator(std::uint8_t* data, std::size_t size, std::size_t max_size, \
                                                 unsigned int seed) {                                     \
    return ::selftune::fuzz::mutate_json(data, size, max_size, seed);                                     \
  }
